"""Real Ray for tests: a `ray start --head` cluster on this machine, and launch runs."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def tiny() -> list[str]:
    """Flags that make a run cheap (small batches, one test stimulus) and give it a free
    gRPC port."""
    return ["--batch-size", "20", "--buffer-size", "100", "--eval-stimuli", "1", "--log-every", "1",
            "--no-tensorboard", "--grpc-address", f"127.0.0.1:{free_port()}"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def ensure_ray_token() -> None:
    """`ray start` needs a token when token auth is on (Ray's default); make one as a
    user would (`ray get-auth-token --generate`) if this machine has none."""
    if not os.environ.get("RAY_AUTH_TOKEN") and not Path(
            os.environ.get("RAY_AUTH_TOKEN_PATH", Path.home() / ".ray" / "auth_token")).is_file():
        subprocess.run([sys.executable, "-m", "ray.scripts.scripts", "get-auth-token", "--generate"],
                       check=True, capture_output=True)


def ray_cli(*args: str, **kwargs) -> subprocess.CompletedProcess:
    """The `ray` CLI of this environment, with its bin folder first on PATH (as in an
    activated venv), so the `python` of jobs and nodes is this environment's."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    return subprocess.run([sys.executable, "-m", "ray.scripts.scripts", *args], capture_output=True, text=True,
                          env=env, **kwargs)


def short_temp_dir(prefix: str) -> Path:
    """Ray's socket paths must stay under 107 bytes: pytest's tmp paths are too long."""
    return Path(tempfile.mkdtemp(prefix=prefix, dir="/tmp"))


class Cluster:
    """A head node started with `ray start`, stopped with `ray stop` (its own temp dir and ports)."""

    def __init__(self, num_cpus: int = 2, dashboard: bool = False):
        ensure_ray_token()
        self.tmp = tmp = short_temp_dir("aec_ray_")
        self.port = free_port()
        self.dashboard_port = free_port()
        out = ray_cli("start", "--head", f"--num-cpus={num_cpus}", f"--port={self.port}",
                      f"--dashboard-port={self.dashboard_port}", f"--temp-dir={tmp}",
                      f"--include-dashboard={'true' if dashboard else 'false'}", "--disable-usage-stats",
                      f"--metrics-export-port={free_port()}")
        if out.returncode != 0:
            raise RuntimeError(f"ray start failed:\n{out.stdout}\n{out.stderr}")
        self.address = re.search(r"ray start --address='([^']+)'", out.stdout + out.stderr).group(1)

    def stop(self) -> None:
        ray_cli("stop", "--force")
        shutil.rmtree(self.tmp, ignore_errors=True)


@contextlib.contextmanager
def attached_cluster(**kwargs):
    """A Cluster with this test process attached to it as a Ray driver (namespace aec_dist)."""
    import ray

    c = Cluster(**kwargs)
    ray.init(address=c.address, namespace="aec_dist", logging_level="ERROR")
    try:
        yield c
    finally:
        ray.shutdown()
        c.stop()


def launch(args: list[str], cwd: Path, timeout: float = 300, **kwargs) -> subprocess.CompletedProcess:
    """Run `python -m aec_dist.launch` (the real entry point) to completion."""
    return subprocess.run([sys.executable, "-m", "aec_dist.launch", *args], cwd=cwd, capture_output=True,
                          text=True, timeout=timeout, **kwargs)


def start_launch(args: list[str], cwd: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "aec_dist.launch", *args], cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def wait_for(predicate, timeout: float, interval: float = 0.5, what: str = "condition"):
    deadline = time.time() + timeout
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")

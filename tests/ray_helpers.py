"""Real Ray for tests: a `ray start --head` cluster on this machine, and launch runs."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EMBEDDED = ["--address", "local"]
"""A launch's own embedded Ray, whatever else runs on this machine (the session's bystander
cluster included: with no --address, a launch joins a running cluster)."""


def tiny() -> list[str]:
    """Flags that make a run cheap (small batches, one test stimulus) and give it a free
    gRPC port."""
    return ["--batch-size", "20", "--buffer-size", "100", "--eval-stimuli", "1", "--eval-large-stimuli", "1",
            "--log-every", "1",
            "--no-tensorboard", "--grpc-address", f"127.0.0.1:{free_port()}"]


def grpc_address(flags: list[str]) -> str:
    """The --grpc-address in a flag list (the free port tiny() chose)."""
    return flags[flags.index("--grpc-address") + 1]


def grpc_status(stub):
    """The run's GetStatus over gRPC, or None while the launch does not answer."""
    import grpc

    from aec_dist.v1 import status_pb2 as pb

    try:
        return stub.GetStatus(pb.GetStatusRequest(), timeout=5)
    except grpc.RpcError:
        return None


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
    """A head node started with `ray start` with its own temp dir and ports, stopped by
    ending its own processes."""

    def __init__(self, num_cpus: int = 2, dashboard: bool = False):
        ensure_ray_token()
        self.tmp = tmp = short_temp_dir("aec_ray_")
        self.port = free_port()
        self.dashboard_port = free_port()
        # Every port its own: two clusters on one machine would otherwise share Ray's fixed
        # defaults (the dashboard agent's 52365, the client server's 10001) and one would lose.
        out = ray_cli("start", "--head", f"--num-cpus={num_cpus}", f"--port={self.port}",
                      f"--dashboard-port={self.dashboard_port}", f"--temp-dir={tmp}",
                      f"--include-dashboard={'true' if dashboard else 'false'}", "--disable-usage-stats",
                      f"--metrics-export-port={free_port()}", f"--dashboard-agent-listen-port={free_port()}",
                      f"--ray-client-server-port={free_port()}")
        if out.returncode != 0:  # (a start that timed out can leave its GCS and daemons running)
            self.stop()
            raise RuntimeError(f"ray start failed:\n{out.stdout}\n{out.stderr}")
        self.address = re.search(r"ray start --address='([^']+)'", out.stdout + out.stderr).group(1)

    def stop(self) -> None:
        """Stop this cluster's processes only (`ray stop` would end every Ray on the machine,
        a user's run included)."""
        stop_node(self.tmp)
        shutil.rmtree(self.tmp, ignore_errors=True)


def _processes() -> dict[int, tuple[int, str]]:
    """pid -> (parent pid, command line), from /proc."""
    out = {}
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
                ppid = int((Path("/proc") / pid / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            out[int(pid)] = (ppid, cmd)
    return out


def descendants(pid: int) -> dict[int, str]:
    """The processes below `pid` (an embedded Ray's are below its launcher): pid -> command line."""
    procs = _processes()
    found = {pid}
    grew = True
    while grew:
        children = {p for p, (ppid, _) in procs.items() if ppid in found} - found
        found |= children
        grew = bool(children)
    return {p: procs[p][1] for p in found - {pid} if p in procs}


def node_processes(temp_dir: Path) -> set[int]:
    """The processes of the Ray node started with --temp-dir=temp_dir: Ray's own programs
    (this environment's python or Ray's binaries) whose command line names it (raylet, GCS,
    dashboard, log monitor...), and all their descendants (the worker processes, renamed
    ray::<Actor> by Ray). Anyone else's process that merely names the folder (a `tail -f` of
    its logs) is not one of them."""
    procs = _processes()
    ray_programs = (sys.prefix, sys.executable, os.path.dirname(ray_package()))
    found = {pid for pid, (_, cmd) in procs.items() if str(temp_dir) in cmd and pid != os.getpid()
             and cmd.split(" ", 1)[0].startswith(ray_programs)}
    grew = True
    while grew:
        children = {pid for pid, (ppid, _) in procs.items() if ppid in found} - found
        found |= children
        grew = bool(children)
    return found


def ray_package() -> str:
    import ray

    return os.path.dirname(ray.__file__)


def stop_node(temp_dir: Path, grace_s: float = 2.0, sig: int = signal.SIGTERM) -> None:
    """End one Ray node's processes: `sig`, then SIGKILL whatever is left after grace_s.
    (Ray 2.61's GCS, raylet, autoscaler monitor and runtime-env agent catch SIGTERM and here
    were all still running 10 s later: a longer grace only delays the SIGKILL.)"""
    for attempt in (sig, signal.SIGKILL):
        pids = node_processes(temp_dir)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, attempt)
        deadline = time.time() + grace_s
        while pids and time.time() < deadline:
            pids = {p for p in pids if Path(f"/proc/{p}").exists() and not _zombie(p)}
            time.sleep(0.2)
        if not pids:
            return


def _zombie(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return False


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


def _own_ray(args: list[str], embedded: bool) -> list[str]:
    return [*EMBEDDED, *args] if embedded and "--address" not in args else args


def launch(args: list[str], cwd: Path, timeout: float = 300, embedded: bool = True, **kwargs
           ) -> subprocess.CompletedProcess:
    """Run `python -m aec_dist.launch` (the real entry point) to completion; without an
    --address in args, on its own embedded Ray (embedded=False: as a user would type it)."""
    return subprocess.run([sys.executable, "-m", "aec_dist.launch", *_own_ray(args, embedded)], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout, **kwargs)


def start_launch(args: list[str], cwd: Path, embedded: bool = True) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "aec_dist.launch", *_own_ray(args, embedded)], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


class Output:
    """A started launch's output (stdout and stderr), read as it comes by a thread: a test can
    wait for a line while the launch runs, and have the whole text when it has ended."""

    def __init__(self, proc: subprocess.Popen):
        import threading

        self.proc, self.lines = proc, []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def text(self) -> str:
        return "".join(self.lines)

    def wait(self, timeout: float) -> str:
        """The whole output, once the launch has exited (within timeout)."""
        self.proc.wait(timeout=timeout)
        self._thread.join(timeout=10)
        return self.text()


HANG_GUARD_S = 300.0
"""How long wait_for waits: a hang guard, never a verdict on speed (a run's start and first
episodes took > 120 s on a 2-core machine busy with another training run), so only a run
that stopped moving fails it. The callers give no timeout of their own: one under this would
only look like a limit."""


def wait_for(predicate, what: str = "condition", interval: float = 0.5):
    """The predicate's first true value, within HANG_GUARD_S."""
    deadline = time.time() + HANG_GUARD_S
    while time.time() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise TimeoutError(f"timed out after {HANG_GUARD_S:.0f} s waiting for {what}")

"""deploy/: manifests parse and run aec_dist; `ray job submit` and a two-node cluster for real."""

import json
import re
import shlex
import signal
import time
from pathlib import Path

import pytest
import yaml

from aec_dist.flags import build_parser, config_from_args
from tests.ray_helpers import (
    Cluster,
    free_port,
    grpc_address,
    grpc_status,
    ray_cli,
    short_temp_dir,
    start_launch,
    stop_node,
    tiny,
    wait_for,
)

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
IMAGE = re.search(r"-t (\S+) \.", (DEPLOY / "Dockerfile").read_text()).group(1)


def launch_config(command: str):
    """The Config a `python -m aec_dist.launch ...` command line would run with."""
    words = shlex.split(command)
    assert words[:3] == ["python", "-m", "aec_dist.launch"], command
    parser = build_parser("launch", "")
    return config_from_args(parser.parse_args(words[3:]), parser)


def containers(spec: dict) -> list[dict]:
    groups = [spec["headGroupSpec"], *spec["workerGroupSpecs"]]
    return [c for g in groups for c in g["template"]["spec"]["containers"]]


def test_dockerfile_installs_the_package_with_cpu_torch():
    text = (DEPLOY / "Dockerfile").read_text()
    assert text.startswith("#") and "FROM python:3.11" in text
    assert 'pip install "torch==2.13.0" --index-url https://download.pytorch.org/whl/cpu' in text
    assert "RUN pip install ." in text and "COPY aec_dist ./aec_dist" in text
    assert IMAGE == "aec-dist:0.1.0"


def test_cluster_launcher_yaml():
    cfg = yaml.safe_load((DEPLOY / "cluster.yaml").read_text())
    assert cfg["head_node_type"] in cfg["available_node_types"] and len(cfg["available_node_types"]) >= 2
    assert cfg["file_mounts"] == {"~/aec_dist": "."}
    assert any("pip install -e ~/aec_dist" in c for c in cfg["setup_commands"])
    assert any("torch==2.13.0" in c and "whl/cpu" in c for c in cfg["setup_commands"])
    assert any(c.startswith("ray start --head") for c in cfg["head_start_ray_commands"])
    assert any("ray start --address=$RAY_HEAD_IP:6379" in c for c in cfg["worker_start_ray_commands"])


def test_kuberay_manifests_name_the_image_and_entrypoint():
    cluster, service = yaml.safe_load_all((DEPLOY / "kuberay" / "raycluster.yaml").read_text())
    assert cluster["kind"] == "RayCluster" and cluster["apiVersion"] == "ray.io/v1"
    assert cluster["spec"]["authOptions"] == {"mode": "token"}
    assert {c["image"] for c in containers(cluster["spec"])} == {IMAGE}
    assert service["kind"] == "Service" and service["spec"]["ports"][0]["port"] == 50051
    job = yaml.safe_load((DEPLOY / "kuberay" / "rayjob.yaml").read_text())
    assert job["kind"] == "RayJob" and job["spec"]["rayClusterSpec"]["authOptions"] == {"mode": "token"}
    assert {c["image"] for c in containers(job["spec"]["rayClusterSpec"])} == {IMAGE}
    config = launch_config(job["spec"]["entrypoint"])  # every flag is a valid one
    cpus = sum(int(c["resources"]["requests"]["cpu"]) * g.get("replicas", 1)
               for g in job["spec"]["rayClusterSpec"]["workerGroupSpecs"]
               for c in g["template"]["spec"]["containers"])
    assert config.workers <= cpus and config.grpc_address.startswith("0.0.0.0:")
    # bound beyond the pod: TLS from a mounted secret, reads behind the token
    assert config.grpc_read_token and config.grpc_tls_cert.startswith("/etc/aec-dist-tls/")
    head = job["spec"]["rayClusterSpec"]["headGroupSpec"]["template"]["spec"]
    tls = next(m for m in head["containers"][0]["volumeMounts"] if config.grpc_tls_cert.startswith(m["mountPath"]))
    assert next(v for v in head["volumes"] if v["name"] == tls["name"])["secret"]["secretName"]
    # the run directory lives on the claimed volume, not on the head pod's own disk
    mount = next(m for m in head["containers"][0]["volumeMounts"] if config.run_dir.startswith(m["mountPath"] + "/"))
    volume = next(v for v in head["volumes"] if v["name"] == mount["name"])
    claim = yaml.safe_load((DEPLOY / "kuberay" / "runs-pvc.yaml").read_text())
    assert claim["kind"] == "PersistentVolumeClaim"
    assert volume["persistentVolumeClaim"]["claimName"] == claim["metadata"]["name"]


def test_readme_commands_are_the_real_ones():
    text = (DEPLOY / "README.md").read_text()
    for command in ("ray up deploy/cluster.yaml", "ray job submit", "kubectl apply -f deploy/kuberay/raycluster.yaml",
                    "kubectl apply -f deploy/kuberay/rayjob.yaml", "kubectl apply -f deploy/kuberay/runs-pvc.yaml",
                    "ray get-auth-token", "docker build -f deploy/Dockerfile"):
        assert command in text, command
    for line in text.splitlines():
        if line.startswith("    ") and "-- python -m aec_dist.launch" in line:  # the code lines
            launch_config(line.split("-- ", 1)[1].strip().rstrip("\\").strip())


@pytest.fixture(scope="module")
def cluster():
    c = Cluster(num_cpus=2, dashboard=True)
    yield c
    c.stop()


@pytest.mark.slow
def test_ray_job_submit_runs_the_launch(cluster, tmp_path):
    api = f"http://127.0.0.1:{cluster.dashboard_port}"
    run_dir = tmp_path / "run"
    def submit():
        return ray_cli("job", "submit", "--address", api, "--working-dir", str(ROOT), "--submission-id", "aec-test",
                       "--no-wait", "--", "python", "-m", "aec_dist.launch", "--workers", "2", "--episodes", "8",
                       "--eval-every", "0", "--run-dir", str(run_dir), *tiny(), timeout=120)

    # A fresh head's job agent registers a few seconds after `ray start` returns; until then
    # the jobs API says "No available agent to submit job, please try again later".
    deadline = time.time() + 90
    while (out := submit()).returncode != 0 and "No available agent" in out.stderr and time.time() < deadline:
        time.sleep(3)
    assert out.returncode == 0, out.stdout + out.stderr
    def job_status() -> str:
        out = ray_cli("job", "status", "--address", api, "aec-test")
        return out.stdout + out.stderr  # the CLI reports through its logger, on stderr

    final = wait_for(lambda: (text := job_status()) and re.search(r"succeeded|failed|stopped", text, re.I) and text,
                     interval=2, what="the job to end")
    assert re.search("succeeded", final, re.I), final
    logs = ray_cli("job", "logs", "--address", api, "aec-test").stdout
    assert "final test error" in logs and "episodes 8/8" in logs
    assert (run_dir / "checkpoint.pt").is_file()


@pytest.mark.slow
def test_two_nodes_then_one(cluster, tmp_path, status_stub):
    """Workers spread over a head and a second node; the second node dies; training goes
    on (the lost worker is reported, then rescheduled on the head's free CPU)."""
    node2_dir = short_temp_dir("aec_node2_")
    # Its own IP (a loopback alias), so that drivers on this machine attach to the head's
    # raylet, as they would on a real second machine.
    out = ray_cli("start", f"--address={cluster.address}", "--num-cpus=1", f"--temp-dir={node2_dir}",
                  "--node-ip-address=127.0.0.2", "--disable-usage-stats", f"--dashboard-agent-listen-port={free_port()}",
                  f"--metrics-export-port={free_port()}")
    assert out.returncode == 0, out.stdout + out.stderr
    flags = tiny()
    proc = start_launch(["--address", cluster.address, "--workers", "2", "--episodes", "0", "--eval-every", "0",
                         "--run-dir", "run", *flags], cwd=tmp_path)
    stub = status_stub(grpc_address(flags))

    try:
        s = wait_for(lambda: (st := grpc_status(stub)) and len(st.workers) == 2 and all(w.episodes >= 2 for w in st.workers)
                     and st, what="both workers training")
        nodes = {w.node_id for w in s.workers}
        assert len(nodes) == 2  # one worker on each node
        listed = json.loads(ray_cli("list", "actors", "--address", f"http://127.0.0.1:{cluster.dashboard_port}",
                                    "--format", "json", "--filter", "state=ALIVE").stdout)
        workers = [a for a in listed if a["class_name"] == "SimulatorWorker" and s.run_id in a["name"]]
        assert {a["node_id"] for a in workers} == nodes
        server = next(a for a in listed if a["name"] == f"aec-param-server-{s.run_id}")
        assert server["node_id"] == s.server_node_id
        listed_nodes = json.loads(ray_cli("list", "nodes", "--address", f"http://127.0.0.1:{cluster.dashboard_port}",
                                          "--format", "json").stdout)
        node2 = next(n["node_id"] for n in listed_nodes if n["node_ip"] == "127.0.0.2")  # by its address
        victim = next(w.index for w in s.workers if w.node_id == node2)
        assert s.server_node_id != node2  # the server stays with the launcher, on the head
        stop_node(node2_dir, sig=signal.SIGKILL)  # the second node dies
        def worker(st):
            return next((w for w in st.workers if w.index == victim), None) if st else None

        lost = wait_for(lambda: (st := grpc_status(stub)) and worker(st) and f"its node {node2[:12]} died" in worker(st).last_loss
                        and st, what="the dead node's worker to be reported lost")
        episodes_then = lost.episodes
        back = wait_for(lambda: (st := grpc_status(stub)) and worker(st).state == "running" and worker(st).node_id != node2
                        and st.episodes > episodes_then + 5 and st, what="training to go on")
        # The worker process was restarted elsewhere; the parameter server never went away.
        assert worker(back).restarts >= 1 and back.server_restarts == 0 and proc.poll() is None
        assert worker(back).last_loss == worker(lost).last_loss  # what happened stays visible
    except TimeoutError as e:
        timed_out = e
    else:
        timed_out = None
    finally:  # the launch is stopped whatever failed, and its output kept
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=90)
    if timed_out:
        raise AssertionError(f"{timed_out}; the launch printed:\n{out}") from timed_out
    assert proc.returncode == 0, out
    assert f"worker {victim} lost: its node {node2[:12]} died" in out

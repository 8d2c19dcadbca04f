"""The gRPC status service, CLI and Ray metrics: a real server and real clients on
loopback, during a short real training run on a `ray start` cluster."""

import json
import os
import re
import shutil
import stat
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import grpc
import numpy as np
import pytest
import ray
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

from aec_dist.learner import checkpoint
from aec_dist.tokens import resolve_token
from aec_dist.v1 import status_pb2 as pb
from aec_dist.v1 import status_pb2_grpc as pb_grpc
from tests.ray_helpers import attached_cluster, free_port, grpc_address, launch, start_launch, tiny, wait_for


@pytest.fixture(scope="module")
def cluster():
    with attached_cluster(dashboard=True) as c:
        yield c


@pytest.fixture(scope="module")
def run(cluster, tmp_path_factory):
    cwd = tmp_path_factory.mktemp("launch")
    flags = tiny()
    address = grpc_address(flags)
    proc = start_launch(["--address", cluster.address, "--workers", "2", "--episodes", "0", "--eval-every", "10",
                         "--checkpoint-every", "1000", "--run-dir", "run", *flags], cwd=cwd)
    channel = grpc.insecure_channel(address)
    stub = pb_grpc.StatusServiceStub(channel)
    wait_for(lambda: _try(lambda: stub.GetStatus(pb.GetStatusRequest(), timeout=2).state == "running"),
             what="the run to start")
    token = (cwd / "run" / "grpc_token").read_text().strip()
    yield {"proc": proc, "cwd": cwd, "address": address, "stub": stub, "channel": channel, "token": token}
    channel.close()
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def _try(fn):
    try:
        return fn()
    except grpc.RpcError:
        return False


def auth(token):
    return [("authorization", f"Bearer {token}")]


def test_status_moves_and_agrees_with_the_parameter_server(run):
    stub = run["stub"]
    first = stub.GetStatus(pb.GetStatusRequest())
    later = wait_for(lambda: (s := stub.GetStatus(pb.GetStatusRequest())).episodes >= first.episodes + 5 and s,
                     what="episodes to move")
    server = ray.get(ray.get_actor(f"aec-param-server-{later.run_id}").status.remote())
    assert later.run_id == server.run_id and later.server_incarnation == server.server_incarnation
    assert later.weight_version <= server.weight_version and later.episodes <= server.episodes
    assert later.updates_applied == later.weight_version
    assert sorted(w.index for w in later.workers) == [0, 1] and all(w.state == "running" for w in later.workers)
    assert later.throughput.episodes_per_s > 0 and later.staleness.bound == 3 * 2 + 8
    assert "losses/ae_parvo" in later.latest and "errors/train_vergence" in later.latest
    assert later.config["workers"] == "2" and later.episodes_target == 0
    # an open read: no paths, URIs or cluster address (with the token: the whole config)
    assert later.config["run_dir"] == "<set>" and later.config["address"] == "<set>"
    full = stub.GetStatus(pb.GetStatusRequest(), metadata=auth(run["token"]))
    assert full.config["run_dir"].endswith("/run") and full.config["address"] != "<set>"


def test_watch_delivers_updates(run):
    stream = run["stub"].WatchStatus(pb.WatchStatusRequest(interval_s=0))
    versions = []
    for status in stream:
        versions.append(status.weight_version)
        if len(versions) == 4:
            break
    stream.cancel()
    assert versions == sorted(versions) and versions[-1] > versions[0]
    timed = run["stub"].WatchStatus(pb.WatchStatusRequest(interval_s=0.3))
    arrivals = []
    for _, _status in zip(range(3), timed):
        arrivals.append(time.time())
    timed.cancel()
    assert len(arrivals) == 3 and min(np.diff(arrivals)) >= 0.25  # paced by the interval (load only slows it)


def test_watchers_are_capped_keep_slots_for_token_holders_and_do_not_starve_unary_calls(run):
    """Anonymous clients hold at most ANONYMOUS_STREAMS streams (at interval 3600, say): a
    token holder still gets one, up to MAX_STREAMS in all."""
    from aec_dist.status_service import ANONYMOUS_STREAMS, MAX_STREAMS

    watch = pb.WatchStatusRequest(interval_s=0)
    streams = [run["stub"].WatchStatus(watch) for _ in range(ANONYMOUS_STREAMS)]
    try:
        assert all(next(s).run_id for s in streams)  # each is open: its first status has come
        with pytest.raises(grpc.RpcError) as e:
            next(run["stub"].WatchStatus(watch))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "without the token" in e.value.details()
        owned = [run["stub"].WatchStatus(watch, metadata=auth(run["token"])) for _ in range(MAX_STREAMS - len(streams))]
        streams += owned
        assert all(next(s).run_id for s in owned)
        with pytest.raises(grpc.RpcError) as e:
            next(run["stub"].WatchStatus(watch, metadata=auth(run["token"])))
        assert e.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and f"{MAX_STREAMS} WatchStatus" in e.value.details()
        for _ in range(5):  # unary calls are answered meanwhile
            assert run["stub"].GetStatus(pb.GetStatusRequest(), timeout=10).state == "running"
    finally:
        for stream in streams:
            stream.cancel()
    wait_for(lambda: _try(lambda: next(run["stub"].WatchStatus(pb.WatchStatusRequest(interval_s=0)))),
             what="a stream slot to be free again")


def test_health_and_reflection(run):
    health = health_pb2_grpc.HealthStub(run["channel"])
    for service in ("", "aec_dist.v1.StatusService"):
        assert health.Check(health_pb2.HealthCheckRequest(service=service)).status == \
            health_pb2.HealthCheckResponse.SERVING
    db = ProtoReflectionDescriptorDatabase(run["channel"])
    assert "aec_dist.v1.StatusService" in db.get_services()
    proto = db.FindFileContainingSymbol("aec_dist.v1.Status")
    assert proto.package == "aec_dist.v1"


def test_malformed_requests_are_invalid_argument(run):
    stub = run["stub"]
    with pytest.raises(grpc.RpcError) as e:
        next(stub.WatchStatus(pb.WatchStatusRequest(interval_s=-1)))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as e:
        next(stub.WatchStatus(pb.WatchStatusRequest(interval_s=float("nan"))))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as e:  # a hot loop on the launcher: refused
        next(stub.WatchStatus(pb.WatchStatusRequest(interval_s=1e-9)))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "0 (on change) or in [0.1, 3600]" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        stub.GetHistory(pb.GetHistoryRequest(max_points=100_000))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "[0, 5000]" in e.value.details()
    with pytest.raises(grpc.RpcError) as e:
        stub.GetHistory(pb.GetHistoryRequest(max_points=-3))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with pytest.raises(grpc.RpcError) as e:
        stub.StopRun(pb.StopRunRequest(reason="x" * 300), metadata=auth(run["token"]))
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    # a request that is not the message at all: undecodable bytes
    raw = run["channel"].unary_unary("/aec_dist.v1.StatusService/GetHistory", request_serializer=None,
                                     response_deserializer=None)
    with pytest.raises(grpc.RpcError) as e:
        raw(b"\xff\xff\xff\xff")
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert run["stub"].GetStatus(pb.GetStatusRequest()).state == "running"  # still serving


def test_control_needs_the_token(run):
    stub = run["stub"]
    before = stub.GetStatus(pb.GetStatusRequest())
    for metadata in (None, auth("wrong"), [("authorization", run["token"])]):
        for call, request in ((stub.RequestCheckpoint, pb.RequestCheckpointRequest()), (stub.StopRun, pb.StopRunRequest()),
                              (stub.ResizeWorkers, pb.ResizeWorkersRequest(workers=1))):
            with pytest.raises(grpc.RpcError) as e:
                call(request, metadata=metadata)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    mode = stat.S_IMODE(os.stat(run["cwd"] / "run" / "grpc_token").st_mode)
    assert mode == 0o600
    # refused calls changed nothing: still running, no stop asked, no checkpoint written, the same workers
    after = stub.GetStatus(pb.GetStatusRequest())
    assert after.state == "running" and after.stop_reason == "" and not (run["cwd"] / "run" / "checkpoint.pt").exists()
    assert after.last_checkpoint.version == before.last_checkpoint.version and after.workers_target == 2


def test_request_checkpoint_gives_a_loadable_checkpoint(run):
    info = run["stub"].RequestCheckpoint(pb.RequestCheckpointRequest(), metadata=auth(run["token"]))
    ckpt = checkpoint.load(info.path)
    assert ckpt.version == info.version > 0 and info.time > 0


def test_history_has_the_curves(run):
    stub = run["stub"]
    wait_for(lambda: stub.GetStatus(pb.GetStatusRequest()).episodes >= 55 and
             stub.GetStatus(pb.GetStatusRequest()).latest_test.available, what="50 episodes and a test")
    history = stub.GetHistory(pb.GetHistoryRequest())
    assert history.tests and all(t.available for t in history.tests)
    assert history.losses and "losses/ae_magno" in history.losses[0].values
    assert history.losses[0].episode >= 50


def test_status_cli(run):
    out = subprocess.run([sys.executable, "-m", "aec_dist.status", "--address", run["address"], "--json"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 0, out.stderr
    data = json.loads(out.stdout)
    assert data["state"] == "running" and len(data["workers"]) == 2
    out = subprocess.run([sys.executable, "-m", "aec_dist.status", "--address", run["address"]],
                         capture_output=True, text=True, timeout=30)
    assert "weight version" in out.stdout and "worker" in out.stdout and "test error" in out.stdout
    out = subprocess.run([sys.executable, "-m", "aec_dist.status", "--address", f"127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=30)
    assert out.returncode == 1 and "no aec_dist run answers" in out.stderr


def test_a_second_launch_on_the_same_port_fails_clearly(run, cluster, tmp_path):
    out = launch(["--address", cluster.address, "--workers", "1", "--episodes", "5", "--run-dir", "other",
                  "--grpc-address", run["address"]], cwd=tmp_path, timeout=60)
    assert out.returncode == 2 and "cannot serve gRPC on " + run["address"] in out.stderr
    assert run["stub"].GetStatus(pb.GetStatusRequest()).state == "running"


def test_prometheus_endpoint_carries_the_application_metrics(run):
    node = next(n for n in ray.nodes() if n["Alive"])
    url = f"http://{node['NodeManagerAddress']}:{node['MetricsExportPort']}/metrics"
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(url, timeout=10)
    assert e.value.code == 401  # Ray's token auth guards it
    token = open(os.path.expanduser("~/.ray/auth_token")).read().strip()
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    run_id = run["stub"].GetStatus(pb.GetStatusRequest()).run_id

    def scraped():
        text = urllib.request.urlopen(request, timeout=10).read().decode()
        # Ray's OpenTelemetry exporter names them ray_<name>[_<unit>][_total|_bucket]
        return all(f"ray_aec_{name}" in text for name in ("episodes", "updates_applied", "gradient_staleness",
                                                          "loss", "test_error", "train_error", "throughput",
                                                          "weight_version")) and text

    text = wait_for(scraped, interval=2, what="application metrics on the node's endpoint")
    assert f'run="{run_id}"' in text and 'worker="0"' in text and 'loss="ae_parvo"' in text
    assert 'joint="vergence"' in text
    # The Grafana dashboard's every query names series a real run exports: a dropped push
    # (malformed, sent to the run's own server) makes the drop counter appear too.
    from aec_dist.interfaces import Push

    server = ray.get_actor(f"aec-param-server-{run_id}", namespace="aec_dist")
    tag, _ = ray.get(server.latest.remote())
    empty = dict(magno=np.zeros((1, 2, 12, 32, 32), np.uint8), actions=np.zeros((1, 3), np.int64),
                 rewards=np.zeros((1, 3), np.float32))
    assert ray.get(server.push.remote(Push(worker=0, base=tag, gradient=np.zeros(3, np.float32), **empty))).reason \
        == "malformed"
    dashboard = json.loads((Path(__file__).resolve().parents[2] / "deploy" / "grafana" / "aec_dist.json").read_text())
    queried = {name for p in dashboard["panels"] for t in p["targets"] for name in re.findall(r"ray_aec_\w+", t["expr"])}
    assert len(queried) >= 8 and len({p["title"] for p in dashboard["panels"]}) == len(dashboard["panels"])
    text = wait_for(lambda: (t := urllib.request.urlopen(request, timeout=10).read().decode())
                    and all(f"{name}{{" in t for name in queried) and t, interval=3,
                    what="every series the dashboard queries")
    assert all(f"{name}{{" in text for name in queried)


def test_staleness_buckets_read_by_a_client_that_is_not_python(run):
    node = shutil.which("node")
    if node is None:
        pytest.skip("Node.js is not installed: the non-Python client cannot run (install node, e.g. apt-get install "
                    "nodejs, and run this module again)")
    status = wait_for(lambda: (st := run["stub"].GetStatus(pb.GetStatusRequest())).staleness.buckets and st,
                      what="applied gradients")
    out = subprocess.run([node, str(Path(__file__).resolve().parents[1] / "clients" / "staleness_buckets.js")],
                         input=status.SerializeToString(), capture_output=True, check=True)
    buckets = json.loads(out.stdout)
    assert buckets == [{"staleness": b.staleness, "count": b.count} for b in status.staleness.buckets]
    assert {b["staleness"]: b["count"] for b in buckets} == dict(status.staleness.histogram)  # same numbers
    assert [b["staleness"] for b in buckets] == sorted(b["staleness"] for b in buckets)


@pytest.mark.last  # it ends the module's run
def test_stop_run_ends_the_run_cleanly(run):
    response = run["stub"].StopRun(pb.StopRunRequest(reason="test over"), metadata=auth(run["token"]))
    assert response.accepted
    out, _ = run["proc"].communicate(timeout=90)
    assert run["proc"].returncode == 0, out
    assert "stopped by StopRun: test over" in out


def test_the_token_file_is_never_readable_by_others(tmp_path):
    """A token file left with wider permissions (0644) is replaced, not rewritten: the new
    token never passes through a file others can read."""
    old = tmp_path / "grpc_token"
    old.write_text("old\n")
    os.chmod(old, 0o644)
    with open(old) as before:
        assert resolve_token(str(tmp_path), given="new-token-of-16-bytes") == "new-token-of-16-bytes"
        assert before.read() == "old\n"  # the 0644 file never held the new token
    assert stat.S_IMODE(os.stat(old).st_mode) == 0o600 and old.read_text() == "new-token-of-16-bytes\n"
    assert [p.name for p in tmp_path.iterdir()] == ["grpc_token"]  # no temporary left behind


def test_reads_can_need_the_token_and_tls_serves_it_encrypted(tmp_path):
    """--grpc-read-token: reads without the token are refused; --grpc-tls-cert/--grpc-tls-key:
    served over TLS (a plaintext client cannot talk to it, one that trusts the certificate can)."""
    from aec_dist.interfaces import Status
    from aec_dist.status_service import StatusServer

    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(tmp_path / "key.pem"),
                    "-out", str(tmp_path / "cert.pem"), "-days", "1", "-subj", "/CN=localhost",
                    "-addext", "subjectAltName=DNS:localhost,IP:127.0.0.1"], check=True, capture_output=True)

    class Run:  # what the service needs of a run: a status to serve
        def snapshot(self):
            return Status(run_id="tls-run", state="running", config={"run_dir": "/secret/place", "workers": 2})

    server = StatusServer(Run(), f"127.0.0.1:{free_port()}", "the-token", read_token=True,
                          tls=((tmp_path / "cert.pem").read_bytes(), (tmp_path / "key.pem").read_bytes()))
    server.start()
    address = f"127.0.0.1:{server.port}"
    try:
        credentials = grpc.ssl_channel_credentials(root_certificates=(tmp_path / "cert.pem").read_bytes())
        with grpc.secure_channel(address, credentials) as channel:
            stub = pb_grpc.StatusServiceStub(channel)
            with pytest.raises(grpc.RpcError) as e:
                stub.GetStatus(pb.GetStatusRequest(), timeout=10)
            assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED and "--grpc-read-token" in e.value.details()
            status = stub.GetStatus(pb.GetStatusRequest(), timeout=10, metadata=auth("the-token"))
            assert status.run_id == "tls-run" and status.config["run_dir"] == "/secret/place"
        with grpc.insecure_channel(address) as channel:  # plaintext: no conversation at all
            with pytest.raises(grpc.RpcError) as e:
                pb_grpc.StatusServiceStub(channel).GetStatus(pb.GetStatusRequest(), timeout=5,
                                                             metadata=auth("the-token"))
            assert e.value.code() == grpc.StatusCode.UNAVAILABLE
        cli = subprocess.run([sys.executable, "-m", "aec_dist.status", "--address", address, "--json", "--tls-ca",
                              str(tmp_path / "cert.pem")], capture_output=True, text=True, timeout=30,
                             env={**os.environ, "AEC_GRPC_TOKEN": "the-token"})
        assert cli.returncode == 0 and json.loads(cli.stdout)["run_id"] == "tls-run", cli.stderr
    finally:
        server.stop()

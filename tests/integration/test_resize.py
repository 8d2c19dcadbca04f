"""Resizing a live run on a real Ray cluster: 2 -> 3 -> 10 -> 1 workers while it trains,
through the real gRPC service and the status CLI. Nothing applied is lost, the
staleness bound follows the worker count, and with 10 workers (more than the old fixed
bound of 8) nothing is dropped as stale."""

import json
import signal
import subprocess
import sys

import grpc
import pytest
import ray

from aec_dist.v1 import status_pb2 as pb
from aec_dist.v1 import status_pb2_grpc as pb_grpc
from tests.ray_helpers import attached_cluster, grpc_address, grpc_status, start_launch, tiny, wait_for

pytestmark = pytest.mark.slow  # a cluster, a run, workers added and removed


@pytest.fixture(scope="module")
def cluster():
    with attached_cluster(num_cpus=10) as c:  # logical CPUs: the 10 workers share this machine's cores
        yield c


@pytest.fixture(scope="module")
def run(cluster, tmp_path_factory):
    cwd = tmp_path_factory.mktemp("resize")
    flags = tiny()
    address = grpc_address(flags)
    proc = start_launch(["--address", cluster.address, "--workers", "2", "--episodes", "0", "--eval-every", "0",
                         "--run-dir", "run", *flags], cwd=cwd)
    wait_for(lambda: (cwd / "run" / "grpc_token").is_file(), what="the token")
    channel = grpc.insecure_channel(address)
    stub = pb_grpc.StatusServiceStub(channel)
    wait_for(lambda: _status(stub).episodes >= 5, what="5 episodes")
    token = (cwd / "run" / "grpc_token").read_text().strip()
    yield {"proc": proc, "cwd": cwd, "stub": stub, "address": address, "token": token}
    channel.close()
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def _status(stub):
    return grpc_status(stub) or pb.Status()  # an empty one while the run does not answer


def _resize(run, n):
    return run["stub"].ResizeWorkers(pb.ResizeWorkersRequest(workers=n), timeout=180,
                                     metadata=[("authorization", f"Bearer {run['token']}")])


def _running(status):
    return sorted(w.index for w in status.workers if w.state == "running")


def _groups():
    """The cluster's placement groups that hold or wait for CPUs."""
    return {g for g, info in ray.util.placement_group_table().items() if info["state"] in ("CREATED", "PENDING")}


def test_resize_needs_the_token_and_a_valid_count(run):
    before, groups = _status(run["stub"]), _groups()
    with pytest.raises(grpc.RpcError) as e:
        run["stub"].ResizeWorkers(pb.ResizeWorkersRequest(workers=3), timeout=10)
    assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
    with pytest.raises(grpc.RpcError) as e:
        _resize(run, 0)
    assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "[1, 10000]" in e.value.details()
    free = 10 - before.workers_target
    with pytest.raises(grpc.RpcError) as e:
        _resize(run, 11)  # the cluster has 10 CPUs: no room for that many more workers
    assert e.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert f"no CPU for {11 - before.workers_target} more workers: {free:g} of 10 CPUs" in e.value.details()
    after = _status(run["stub"])  # refused as a whole: nothing was started or removed
    assert (after.workers_target, _running(after), after.staleness.bound) == (
        before.workers_target, _running(before), before.staleness.bound)
    assert _groups() == groups  # and no CPU was left reserved


def test_a_run_grows_shrinks_and_reports_each_change_without_losing_an_applied_gradient(run):
    """2 -> 3 (gRPC) -> 10 (the status CLI) -> 1 worker while it trains, then SIGINT."""
    reply = _resize(run, 3)
    assert (reply.workers, list(reply.added), list(reply.removed), reply.staleness_bound) == (3, [2], [], 17)
    new = list(reply.added)  # a new index: its own seed stream
    s = wait_for(lambda: (st := _status(run["stub"])) and any(w.index == new[0] and w.episodes >= 3
                                                             for w in st.workers) and st,
                 what="the added worker to push")
    assert s.workers_target == 3 and s.staleness.bound == 17
    # the status CLI, as a user would resize
    cli = subprocess.run([sys.executable, "-m", "aec_dist.status", "--address", run["address"], "--resize", "10",
                          "--token-file", str(run["cwd"] / "run" / "grpc_token")],
                         capture_output=True, text=True, timeout=300)
    assert cli.returncode == 0, cli.stderr
    assert cli.stdout.startswith("workers 10, added [") and "staleness bound 38" in cli.stdout
    before = _status(run["stub"])
    s = wait_for(lambda: (st := _status(run["stub"])) and len(_running(st)) == 10
                 and all(w.episodes >= 2 for w in st.workers if w.state == "running") and st,
                 what="all 10 workers to push")
    assert s.updates_dropped["stale"] == 0, s.updates_dropped  # the old fixed bound 8 dropped ~35 % at 12
    assert s.staleness.bound == 38 and s.staleness.max <= 38
    assert s.updates_applied > before.updates_applied

    # shrink to 1: the newest go, each after its push in flight
    before = _status(run["stub"])
    reply = _resize(run, 1)
    assert reply.workers == 1 and len(reply.removed) == 9 and 0 not in reply.removed
    # the bound comes down once the removed workers' last pushes are handled
    s = wait_for(lambda: (st := _status(run["stub"])) and _running(st) == [0] and st.workers_target == 1
                 and sum(w.state == "removed" for w in st.workers) == 9 and st, what="9 workers removed")
    assert s.staleness.bound == 11
    later = wait_for(lambda: (st := _status(run["stub"])).episodes >= s.episodes + 5 and st,
                     what="worker 0 to train on alone")
    assert later.updates_dropped["stale"] == 0
    assert all(w.state == "removed" for w in later.workers if w.index != 0)
    assert before.episodes < later.episodes
    # while the run still trains, the removed workers' actors are gone (not only once the launcher ends)
    run_id = later.run_id
    names = [a["name"] for a in ray.util.list_named_actors(all_namespaces=True)
             if isinstance(a, dict) and a.get("name", "").startswith("aec-worker-") and run_id in a["name"]]
    assert names == [f"aec-worker-0-{run_id}"]

    run["proc"].send_signal(signal.SIGINT)
    out, _ = run["proc"].communicate(timeout=90)
    assert run["proc"].returncode == 0, out
    assert "resize: 2 -> 3 workers, added [" in out and "staleness bound 17" in out
    assert "resize: 3 -> 10 workers" in out and "resize: 10 -> 1 workers, removing [" in out
    assert out.count("stopped after its last push") == 9, out
    assert " lost" not in out  # a removal is not a loss
    records = [json.loads(line) for line in (run["cwd"] / "run" / "metrics.jsonl").read_text().splitlines()]
    applied = [r for r in records if r.get("applied")]
    # every applied gradient is one logged episode, numbered without a gap, none twice
    assert [r["step"] for r in applied] == list(range(1, len(applied) + 1))
    assert applied[-1]["version"] == len(applied)
    # every worker of the run had its gradients applied
    assert {r["worker"] for r in applied} == set(range(0, max(r["worker"] for r in applied) + 1))

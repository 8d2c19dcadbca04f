"""Fault tolerance on a real Ray cluster started with `ray start --head`: a worker and the
parameter server (in learner mode: the learner) are SIGKILLed and come back; SIGINT ends
the run cleanly. Each test runs once per mode."""

import json
import os
import re
import signal
import time

import pytest
import ray

from aec_dist.learner import checkpoint
from aec_dist.learner.update import resolve_precision
from tests.ray_helpers import attached_cluster, start_launch, tiny, wait_for


@pytest.fixture(scope="module")
def cluster():
    with attached_cluster(num_cpus=3) as c:  # 2 workers and, in learner mode, the learner
        yield c


# learner mode reports the precision its updates run in: CI runs it again with AEC_NATIVE_BF16=0
@pytest.fixture(scope="module", params=["gradients", pytest.param("learner", marks=pytest.mark.precision)])
def run(cluster, tmp_path_factory, request):
    """A run joined to the cluster, going until stopped, checkpointing every 5 updates."""
    cwd = tmp_path_factory.mktemp("launch")
    proc = start_launch(["--address", cluster.address, "--workers", "2", "--episodes", "0", "--eval-every", "0",
                         "--checkpoint-every", "5", "--mode", request.param, "--run-dir", "run", *tiny()], cwd=cwd)
    info = wait_for(lambda: (cwd / "run" / "run.json").is_file() and json.loads((cwd / "run" / "run.json").read_text()),
                    60, what="run.json")
    server = wait_for(lambda: _actor(f"aec-param-server-{info['run_id']}"), 60, what="the parameter server")
    yield {"proc": proc, "cwd": cwd, "run_id": info["run_id"], "server": server}
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def _actor(name):
    try:
        return ray.get_actor(name)
    except ValueError:
        return None


def status(run):
    return ray.get(run["server"].status.remote(), timeout=60)


def test_joins_the_running_cluster_and_trains(run):
    s = wait_for(lambda: (st := status(run))["counters"]["episodes"] >= 10 and st, 120, what="10 episodes")
    assert set(s["workers"]) == {0, 1} and all(w["state"] == "running" for w in s["workers"].values())


def test_a_killed_worker_is_restarted_with_its_buffer(run):
    before = status(run)
    victim = before["workers"][0]
    os.kill(victim["pid"], signal.SIGKILL)
    after = wait_for(lambda: (st := status(run))["workers"][0].get("restarts", 0) == 1
                     and st["workers"][0]["pid"] != victim["pid"] and st, 120, what="the worker's restart")
    # Lost: at most the episode in flight. Its buffer came back from the server's mirror.
    assert after["workers"][0]["restored_transitions"] >= min(100, 10 * victim["episodes"])
    resumed = wait_for(lambda: (st := status(run))["workers"][0]["episodes"] >= victim["episodes"] + 3 and st,
                       120, what="the restarted worker to push again")
    assert resumed["counters"]["episodes"] > before["counters"]["episodes"]
    assert run["proc"].poll() is None


def test_a_killed_parameter_server_restarts_from_its_checkpoint(run):
    before = wait_for(lambda: (st := status(run))["checkpoint"]["version"] >= 5 and st, 120, what="a checkpoint")
    os.kill(before["pid"], signal.SIGKILL)
    after = wait_for(lambda: (st := status(run))["incarnation"] != before["incarnation"] and st, 120,
                     what="the server's restart")
    assert after["version"] >= before["checkpoint"]["version"]  # never back past the checkpoint
    assert after["counters"]["restarts"] == before["counters"]["restarts"] + 1
    assert after["restored_from"].endswith("checkpoint.pt")
    carried_on = wait_for(lambda: (st := status(run))["counters"]["episodes"] >= after["counters"]["episodes"] + 5
                          and st, 120, what="the workers to carry on")
    # Every worker had an episode in flight on the old incarnation's weights: dropped, not applied.
    assert carried_on["counters"]["dropped_restart"] >= 1 and run["proc"].poll() is None
    assert set(carried_on["workers"]) == {0, 1}  # both workers pushed to the new incarnation
    # Ray's restart record counts the server's restart; the workers told it theirs.
    assert carried_on["workers"][0]["restarts"] == 1 and carried_on["workers"][1]["restarts"] == 0
    assert carried_on["node"] == before["node"]  # pinned to the launcher's node
    # the restarted learner computes where the first one did (no GPU here: the CPU)
    assert carried_on["learner_device"] == before["learner_device"]
    # what the detection gives on this CPU (fp32 where bf16 is not native, or with AEC_NATIVE_BF16=0)
    assert before["learner_device"] == ("" if before["mode"] == "gradients" else f"cpu {resolve_precision('auto')}")


def test_sigint_checkpoints_and_exits_cleanly(run):
    last = status(run)
    start = time.time()
    run["proc"].send_signal(signal.SIGINT)
    out, _ = run["proc"].communicate(timeout=60)
    assert run["proc"].returncode == 0, out
    assert time.time() - start < 45
    assert "stopped by SIGINT" in out
    # the run's own line for the killed worker: which one, what it lost, that it is back
    assert re.search(r"^worker 0 back \(restart 1, pid \d+\): lost its episode in flight; replay buffer restored "
                     r"from the server \(\d+ transitions\)$", out, re.M), out
    ckpt = checkpoint.load(run["cwd"] / "run")
    assert ckpt.version >= last["version"] and ckpt.run_id == run["run_id"]
    rid = run["run_id"]
    names = [f"aec-param-server-{rid}", f"aec-evaluator-{rid}", f"aec-worker-0-{rid}", f"aec-worker-1-{rid}"]
    assert [n for n in names if _actor(n) is not None] == []  # no actor of the run is left

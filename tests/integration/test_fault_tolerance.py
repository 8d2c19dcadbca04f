"""Fault tolerance on a real Ray cluster started with `ray start --head`: a worker and the
parameter server (in learner mode: the learner) are SIGKILLed and come back; SIGINT ends
the run cleanly. Each test runs once per mode."""

import json
import os
import re
import signal

import pytest
import ray

from aec_dist.learner import checkpoint
from aec_dist.learner.precision import resolve_precision
from aec_dist.logs import read_jsonl
from tests.ray_helpers import Output, attached_cluster, start_launch, tiny, wait_for

pytestmark = pytest.mark.slow  # real kills on a cluster, in both modes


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
                    what="run.json")
    server = wait_for(lambda: _actor(f"aec-param-server-{info['run_id']}"), what="the parameter server")
    yield {"proc": proc, "output": Output(proc), "cwd": cwd, "run_id": info["run_id"], "server": server}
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
    s = wait_for(lambda: (st := status(run)).episodes >= 10 and st, what="10 episodes")
    assert set(s.workers) == {0, 1} and all(w.state == "running" for w in s.workers.values())


def test_a_killed_worker_is_restarted_with_its_buffer(run):
    before = status(run)
    victim = before.workers[0]
    os.kill(victim.pid, signal.SIGKILL)
    after = wait_for(lambda: (st := status(run)).workers[0].restarts == 1 and st.workers[0].pid != victim.pid and st,
                     what="the worker's restart")
    # Lost: at most the episode in flight. Its buffer came back from the server's mirror.
    assert after.workers[0].restored_transitions >= min(100, 10 * victim.episodes)
    resumed = wait_for(lambda: (st := status(run)).workers[0].episodes >= victim.episodes + 3 and st,
                       what="the restarted worker to push again")
    assert resumed.episodes > before.episodes
    assert run["proc"].poll() is None
    # the run's own line for it: which one, what it lost, that it is back
    line = r"^worker 0 back \(restart 1, pid \d+\): lost its episode in flight; replay buffer restored from the " \
           r"server \(\d+ transitions\)$"
    wait_for(lambda: re.search(line, run["output"].text(), re.M), what="the launch's line for it")


def test_a_killed_parameter_server_restarts_from_its_checkpoint(run):
    before = wait_for(lambda: (st := status(run)).last_checkpoint.version >= 5 and st, what="a checkpoint")
    os.kill(before.server_pid, signal.SIGKILL)
    after = wait_for(lambda: (st := status(run)).server_incarnation != before.server_incarnation and st,
                     what="the server's restart")
    assert after.weight_version >= before.last_checkpoint.version  # never back past the checkpoint
    assert after.server_restarts == before.server_restarts + 1
    assert after.restored_from.endswith("checkpoint.pt")
    carried_on = wait_for(lambda: (st := status(run)).episodes >= after.episodes + 5 and st,
                          what="the workers to carry on")
    # Every worker had an episode in flight on the old incarnation's weights: dropped, not applied.
    assert carried_on.updates_dropped["restart"] >= 1 and run["proc"].poll() is None
    assert set(carried_on.workers) == {0, 1}  # both workers pushed to the new incarnation
    # Ray's restart record counts the server's restart; the workers told it theirs (as before the kill,
    # whatever this module's other tests did to them)
    assert [carried_on.workers[i].restarts for i in (0, 1)] == [before.workers[i].restarts for i in (0, 1)]
    assert carried_on.server_node_id == before.server_node_id  # pinned to the launcher's node
    # the restarted learner computes where the first one did (no GPU here: the CPU)
    assert carried_on.learner_device == before.learner_device
    # what the detection gives on this CPU (fp32 where bf16 is not native, or with AEC_NATIVE_BF16=0)
    assert before.learner_device == ("" if before.mode == "gradients" else f"cpu {resolve_precision('auto')}")
    # one line of the run's own says it, with what it cost; Ray's raw paragraph about the death does not
    line = (rf"^parameter server restarted \(restart {after.server_restarts}, pid {after.server_pid}\) from the "
            rf"checkpoint at version "
            rf"{after.weight_version}: \d+ updates lost since, \d+ pushes dropped \(computed on the lost weights\)$")
    wait_for(lambda: re.search(line, run["output"].text(), re.M), what="the launch's line for the restart")
    assert "A worker died or was killed" not in run["output"].text()


@pytest.mark.last  # it ends the module's run
def test_sigint_checkpoints_and_exits_cleanly(run):
    last = status(run)
    run["proc"].send_signal(signal.SIGINT)
    out = run["output"].wait(timeout=300)  # (a hang guard: no wall-clock limit a loaded machine can miss)
    assert run["proc"].returncode == 0, out
    assert "stopped by SIGINT" in out
    ckpt = checkpoint.load(run["cwd"] / "run")
    assert ckpt.version >= last.weight_version and ckpt.run_id == run["run_id"]
    # the server was closed before the launcher exited: its log holds every episode up to the checkpoint
    steps = {r["step"] for r in read_jsonl(run["cwd"] / "run" / "metrics.jsonl") if r.get("applied")}
    assert set(range(1, ckpt.counters["episodes"] + 1)) <= steps


def test_a_killed_weight_shard_restarts_the_server_while_workers_and_evaluations_go_on(cluster, tmp_path):
    """--shards 3 with workers and the evaluator: a shard SIGKILLed mid-run makes the server
    restart from its checkpoint with new shards; the workers and the evaluator, who fetch
    the weights from the shards, wait for it instead of dying, and the run goes on."""
    proc = start_launch(["--address", cluster.address, "--workers", "2", "--episodes", "0", "--eval-every", "5",
                         "--checkpoint-every", "5", "--shards", "3", "--run-dir", "run", *tiny()], cwd=tmp_path)
    output = Output(proc)
    try:
        info = wait_for(lambda: (tmp_path / "run" / "run.json").is_file()
                        and json.loads((tmp_path / "run" / "run.json").read_text()), what="run.json")
        server = wait_for(lambda: _actor(f"aec-param-server-{info['run_id']}"), what="the parameter server")

        def tests_logged():
            log = tmp_path / "run" / "metrics.jsonl"
            return [r for r in read_jsonl(log) if "errors/test_pan" in r] if log.is_file() else []

        before = wait_for(lambda: (st := ray.get(server.status.remote())).last_checkpoint.version >= 5
                          and tests_logged() and st, what="a checkpoint and a test")
        os.kill(before.shards[1]["pid"], signal.SIGKILL)
        after = wait_for(lambda: (st := _try_status(server)) and st.server_incarnation != before.server_incarnation
                         and st.episodes > before.episodes + 3 and st, what="the server's restart, and training")
        assert not {s["pid"] for s in after.shards} & {s["pid"] for s in before.shards}  # new shards
        assert all(w.restarts == 0 for w in after.workers.values())  # no worker died of it
        n = len(tests_logged())
        wait_for(lambda: len(tests_logged()) >= n + 1, what="an evaluation after the restart")
        assert proc.poll() is None
    finally:
        proc.send_signal(signal.SIGINT)
    out = output.wait(timeout=120)
    assert proc.returncode == 0 and "parameter server restarted (restart 1" in out, out


def _try_status(server):
    try:
        return ray.get(server.status.remote(), timeout=30)
    except ray.exceptions.RayError:
        return None

"""The parameter-server actor on a real local Ray: staleness, rejection, publishing,
and status answered while updates queue."""

import time

import numpy as np
import pytest
import ray

from aec_dist.config import Config
from aec_dist.interfaces import Push, WeightsTag
from aec_dist.learner import checkpoint
from aec_dist.learner.networks import AECNet
from aec_dist.logs import read_jsonl
from aec_dist.param_server import actor as ps_actor
from aec_dist.param_server import server as ps
from tests.ray_helpers import wait_for


@pytest.fixture()
def server(local_ray, tmp_path):
    config = Config(run_dir=str(tmp_path / "run"), max_staleness=2, buffer_size=100, batch_size=10,
                    checkpoint_every=1000, tensorboard=False)
    actor = ps_actor.create(config, "testrun", "", ray.get_runtime_context().get_node_id(), publish_interval_s=0.0)
    yield actor, config
    ray.kill(actor, no_restart=True)


N = AECNet().n_params
EMPTY = dict(magno=np.zeros((1, 2, 12, 32, 32), np.uint8), actions=np.zeros((1, 3), np.int64),
             rewards=np.zeros((1, 3), np.float32))


def push(actor, base, grad=None, worker=0):
    grad = np.full(N, 1e-3, np.float32) if grad is None else grad
    return ray.get(actor.push.remote(Push(worker=worker, base=base, gradient=grad, summary={"losses/x": 1.0},
                                          **EMPTY)))


def test_apply_stale_nonfinite_and_restart(server):
    actor, _ = server
    tag, ref = ray.get(actor.latest.remote())
    before = ray.get(ref[0]).flat.copy()
    reply = push(actor, tag)
    assert reply.applied and reply.latest.version == 1
    assert reply.weights_ref == []  # asynchronous workers fetch the newest themselves: no put per push
    after = ray.get(ray.get(actor.latest.remote())[1][0])
    assert after.version == 1 and not np.array_equal(after.flat, before)
    for _ in range(3):  # versions 2, 3, 4, all computed on version 0: staleness 1, 2, then 3 > 2
        reply = push(actor, tag)
    assert (reply.applied, reply.reason, reply.latest.version) == (False, "stale", 3)
    bad = np.full(N, 1e-3, np.float32)
    bad[123] = np.nan
    reply = push(actor, reply.latest, bad)
    assert (reply.applied, reply.reason, reply.latest.version) == (False, "nonfinite", 3)
    reply = push(actor, WeightsTag("other", 3))
    assert reply.reason == "restart"
    reply = push(actor, reply.latest, np.zeros(10, np.float32))
    assert reply.reason == "malformed"
    # a push with no base version (a worker whose fetches all failed) is dropped, the server goes on
    assert push(actor, None).reason == "malformed" and push(actor, reply.latest).latest.version == 4
    status = ray.get(actor.status.remote())
    d = status.updates_dropped
    assert (status.updates_applied, d["stale"], d["nonfinite"], d["restart"], d["malformed"]) == (4, 1, 1, 1, 2)
    assert status.counters["dropped_stale"] == 1  # as checkpoints keep them
    assert status.staleness.histogram == {0: 2, 1: 1, 2: 1}
    assert status.workers[0].episodes == 4 and status.latest["losses/x"] == 1.0


def test_weights_are_published_once_per_version(server):
    actor, _ = server
    (t1, r1), (t2, r2) = ray.get([actor.latest.remote(), actor.latest.remote()])
    assert t1 == t2 and r1[0] == r2[0]  # the same object for everyone
    push(actor, t1)
    (t3, r3), (t4, r4) = ray.get([actor.latest.remote(), actor.latest.remote()])
    assert t3.version == 1 and r3[0] == r4[0] and r3[0] != r1[0]


def test_versions_faster_than_a_put_are_published_at_intervals(local_ray, tmp_path):
    config = Config(run_dir=str(tmp_path / "run"), buffer_size=100, batch_size=10, tensorboard=False)
    actor = ps_actor.create(config, "throttled", "", ray.get_runtime_context().get_node_id(), publish_interval_s=3.0)
    try:
        t0, r0 = ray.get(actor.latest.remote())
        push(actor, t0)
        push(actor, t0)
        t1, r1 = ray.get(actor.latest.remote())  # within 3 s of the last publish: the published one
        assert (t1.version, r1[0]) == (0, r0[0])
        reply = push(actor, t1)  # its staleness is counted against the server's version (2)
        assert reply.applied and reply.latest.version == 3
        assert ray.get(actor.status.remote()).staleness.histogram == {0: 1, 1: 1, 2: 1}
        time.sleep(3.1)
        t2, r2 = ray.get(actor.latest.remote())
        assert t2.version == 3 and ray.get(r2[0]).version == 3
    finally:
        ray.kill(actor, no_restart=True)


def test_status_does_not_queue_behind_updates(server):
    actor, _ = server
    tag, _ = ray.get(actor.latest.remote())
    one = ray.put(Push(worker=1, base=tag, gradient=np.full(N, 1e-4, np.float32), **EMPTY))
    pending = [actor.push.remote(one) for _ in range(200)]  # ~1-2 s of queued updates
    status = ray.get(actor.status.remote())
    ray.get(pending)
    done = status.updates_applied + sum(status.updates_dropped.values())
    assert done < 200, done  # answered while pushes still queued (no wall-clock limit: load would break it)


def test_checkpoint_and_budget(server, tmp_path):
    actor, config = server
    tag, _ = ray.get(actor.latest.remote())
    push(actor, tag)
    info = ray.get(actor.save_checkpoint.remote())
    ckpt = checkpoint.load(info["path"])
    assert ckpt.version == 1 and ckpt.run_id == "testrun" and ckpt.counters["episodes"] == 1
    ray.get(actor.request_stop.remote())
    reply = push(actor, ray.get(actor.latest.remote())[0])
    assert reply.stop and reply.reason == "budget" and not reply.applied


def test_the_perturbation_schedule_follows_the_servers_episode_count(local_ray, tmp_path):
    from aec_dist.actors.worker import SimulatorWorker
    from aec_dist.logs import read_jsonl
    from aec_dist.sim.perturb import NOMINAL, Perturbation

    config = Config(run_dir=str(tmp_path / "run"), buffer_size=100, batch_size=10, tensorboard=False,
                    perturb="2:vergence_gain=1.5,right_blur=1")
    actor = ps_actor.create(config, "perturbed", "", ray.get_runtime_context().get_node_id(), publish_interval_s=0.0)
    try:
        worker = SimulatorWorker(config, 0, ps_actor.actor_name("perturbed"))  # as a worker starting now
        assert worker.env.perturbation == NOMINAL
        tag, _ = ray.get(actor.latest.remote())
        assert push(actor, tag).perturbation == -1
        reply = push(actor, reply_tag := WeightsTag(tag.incarnation, 1))
        assert reply.applied and reply.perturbation == 0 and reply_tag.version == 1
        s = ray.get(actor.status.remote())
        assert (s.perturbation_index, s.perturbation, s.perturbation_since) == (0, "vergence_gain=1.5,right_blur=1", 2)
        # a worker (re)starting now applies the state the run is in, from the server's count
        restarted = SimulatorWorker(config, 1, ps_actor.actor_name("perturbed"))
        assert restarted.env.perturbation == Perturbation(vergence_gain=1.5, right_blur=1.0)
        ray.get(actor.save_checkpoint.remote())  # the writer has written everything before it
        marks = [r for r in read_jsonl(tmp_path / "run" / "metrics.jsonl") if "perturbation/index" in r]
        assert [(r["step"], r["perturbation/text"]) for r in marks] == [(2, "vergence_gain=1.5,right_blur=1")]
    finally:
        ray.kill(actor, no_restart=True)


def test_a_checkpoint_is_never_ahead_of_the_log(local_ray, tmp_path):
    """The writer is held back (a slow disk) while the updates go on: the checkpoint due at
    version 5 holds version 5's state, saved once the log holds step 5, not the live state of
    when the writer reached it (which a SIGKILL would leave ahead of the log)."""
    import threading

    config = Config(run_dir=str(tmp_path / "run"), buffer_size=100, batch_size=10, tensorboard=False,
                    checkpoint_every=5)
    server = ps.ParameterServer(config, "slowdisk")  # in this process: its writer thread is reachable
    release = {3: threading.Event(), 6: threading.Event()}
    write = server.recorder.log.write

    def slow_write(values, step):
        for after, gate in release.items():
            if step > after:
                gate.wait(60)
        write(values, step)

    server.recorder.log.write = slow_write
    try:
        tag, _ = server.latest()
        for _ in range(8):
            assert server.push(Push(worker=0, base=tag, gradient=np.full(N, 1e-4, np.float32), **EMPTY)).applied
        assert server.version == 8 and not (tmp_path / "run" / "checkpoint.pt").exists()
        release[3].set()  # the log can take steps 4..6: version 5's checkpoint follows step 5
        wait_for(lambda: (tmp_path / "run" / "checkpoint.pt").exists(), what="the checkpoint")
        ckpt = checkpoint.load(tmp_path / "run")
        assert ckpt.version == 5 and ckpt.counters["episodes"] == 5  # not the live 8
        logged = [r["step"] for r in read_jsonl(tmp_path / "run" / "metrics.jsonl")]
        assert max(logged) >= ckpt.counters["episodes"]
    finally:
        release[6].set()
        server.close()

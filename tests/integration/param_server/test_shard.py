"""The sharded parameter server (--shards) on a real local Ray: spans, and the same
weights as one server for the same sequence of gradients, bit for bit in fp32."""

import itertools

import numpy as np
import pytest
import ray

from aec_dist.config import Config, ConfigError
from aec_dist.interfaces import Push
from aec_dist.learner import checkpoint
from aec_dist.learner.networks import AECNet
from aec_dist.param_server import actor as ps_actor
from aec_dist.param_server.shard import network_parts, shard_spans
from aec_dist.param_server.wire import fetch_weights

N = AECNet().n_params
EMPTY = dict(magno=np.zeros((1, 2, 12, 32, 32), np.uint8), actions=np.zeros((1, 3), np.int64),
             rewards=np.zeros((1, 3), np.float32))


def test_spans_are_whole_network_parts_covering_the_weights():
    parts = network_parts(AECNet())
    assert [p for p, _ in parts] == ["ae.parvo_fine", "ae.parvo_coarse", "ae.magno_fine", "ae.magno_coarse",
                                     "critic.pan", "critic.tilt", "critic.vergence"]
    ends = np.cumsum([0] + [size for _, size in parts]).tolist()
    for k in range(1, 8):
        spans = shard_spans(k)
        assert len(spans) == k and spans[0][0] == 0 and spans[-1][1] == N
        assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))  # contiguous
        assert {lo for lo, _ in spans} <= set(ends)  # cut only between parts
        # the busiest shard holds the least it can: the best of every way to cut
        best = min(max(b - a for a, b in zip(cut, cut[1:]))
                   for inner in itertools.combinations(ends[1:-1], k - 1) for cut in [[0, *inner, N]])
        assert max(hi - lo for lo, hi in spans) == best
    with pytest.raises(ValueError, match="1..7"):
        shard_spans(8)
    with pytest.raises(ConfigError, match="shards must be in 1..7"):
        Config(shards=0)
    with pytest.raises(ConfigError, match="is for --mode gradients"):
        Config(shards=3, mode="learner")


def _server(tmp_path, name, shards):
    config = Config(run_dir=str(tmp_path / name), max_staleness=20, checkpoint_every=1000, tensorboard=False,
                    shards=shards)
    return ps_actor.create(config, name, "", ray.get_runtime_context().get_node_id(), publish_interval_s=0.0)


def _push(actor, base, grad, shards):
    if shards > 1:  # as a worker: a slice per shard in this process's object store
        sliced = {"gradient_refs": [ray.put(grad[lo:hi]) for lo, hi in shard_spans(shards)],
                  "gradient_max": float(np.abs(grad).max())}
        return actor.push.remote(Push(worker=0, base=base, gradient=None, summary={}, **EMPTY, **sliced))
    return actor.push.remote(Push(worker=0, base=base, gradient=grad, summary={}, **EMPTY))


def test_a_sharded_server_gives_the_same_weights_as_one_server(local_ray, tmp_path):
    one, three = _server(tmp_path, "one", 1), _server(tmp_path, "three", 3)
    rng = np.random.default_rng(0)
    bases = {a: ray.get(a.latest.remote())[0] for a in (one, three)}
    start = fetch_weights(ray.get(three.latest.remote())[1])
    assert np.array_equal(start, fetch_weights(ray.get(one.latest.remote())[1]))  # the same seed's weights
    for step in range(12):
        grad = (rng.standard_normal(N) * 10 ** rng.uniform(-4, 0)).astype(np.float32)
        if step == 5:
            grad[7] = np.inf  # dropped by both: nothing reaches a shard
        replies = ray.get([_push(a, bases[a], grad, s) for a, s in ((one, 1), (three, 3))])
        assert replies[0].reason == replies[1].reason == ("nonfinite" if step == 5 else "applied")
        if step % 4 == 3:  # a few pushes on older weights: staleness as in a run
            bases = {a: ray.get(a.latest.remote())[0] for a in (one, three)}
    (tag1, ref1), (tag3, ref3) = ray.get([one.latest.remote(), three.latest.remote()])
    assert tag1.version == tag3.version == 11
    weights = fetch_weights(ref3)
    assert not np.array_equal(weights, start) and np.array_equal(weights, fetch_weights(ref1))  # bit for bit
    status = ray.get(three.status.remote())
    assert [s["span"] for s in status.shards] == [list(s) for s in shard_spans(3)]
    assert status.shard_versions == [11, 11, 11] and ray.get(one.status.remote()).shards == []
    # a checkpoint joins the shards' weights and Adam state: the same file as one server's
    ray.get([one.save_checkpoint.remote(), three.save_checkpoint.remote()])
    a, b = checkpoint.load(tmp_path / "one"), checkpoint.load(tmp_path / "three")
    assert a.version == b.version == 11 and np.array_equal(a.weights, b.weights)
    assert a.adam["step"] == b.adam["step"] == 11
    for k in ("exp_avg", "exp_avg_sq"):
        x, y = a.adam[k].numpy(), b.adam[k].numpy()
        assert np.array_equal(x, y), (k, x.shape, y.shape, np.abs(x - y).max(), np.flatnonzero(x != y)[:10])
    # a push without its slices is malformed, and changes nothing
    reply = ray.get(three.push.remote(Push(worker=0, base=tag3, gradient=None, summary={}, **EMPTY)))
    assert reply.reason == "malformed" and np.array_equal(fetch_weights(ray.get(three.latest.remote())[1]), weights)
    for actor in (one, three):
        ray.get(actor.close.remote())
        ray.kill(actor, no_restart=True)


def test_a_killed_shard_restarts_the_server_from_its_checkpoint(local_ray, tmp_path):
    """No shard may fall behind the others: one that dies takes the server down with it,
    and Ray restarts the server from its checkpoint with new shards (as after a killed
    server); training goes on from there."""
    import os
    import signal

    from tests.ray_helpers import wait_for

    actor = _server(tmp_path, "killed", 3)
    rng = np.random.default_rng(1)
    tag = ray.get(actor.latest.remote())[0]
    for _ in range(3):
        assert ray.get(_push(actor, tag, rng.standard_normal(N).astype(np.float32) * 1e-3, 3)).applied
    saved = ray.get(actor.save_checkpoint.remote())
    assert saved["version"] == 3
    before = ray.get(actor.status.remote())
    for _ in range(2):
        ray.get(_push(actor, tag, rng.standard_normal(N).astype(np.float32) * 1e-3, 3))
    os.kill(before.shards[1]["pid"], signal.SIGKILL)
    # the next pushes meet the dead shard: the server ends and comes back (their retry says "restart")
    wait_for(lambda: ray.get(_push(actor, tag, np.zeros(N, np.float32), 3)).reason == "restart",
             what="the server to restart")
    after = ray.get(actor.status.remote())
    assert after.server_incarnation != before.server_incarnation and after.server_restarts == 1
    assert after.weight_version == 3 and after.restored_from.endswith("checkpoint.pt")
    assert after.shard_versions == [3, 3, 3]
    assert not {s["pid"] for s in after.shards} & {s["pid"] for s in before.shards}  # new shards
    new_tag, ref = ray.get(actor.latest.remote())
    np.testing.assert_array_equal(fetch_weights(ref), checkpoint.load(tmp_path / "killed").weights)
    assert ray.get(_push(actor, new_tag, np.full(N, 1e-3, np.float32), 3)).applied
    assert ray.get(actor.latest.remote())[0].version == 4
    ray.get(actor.close.remote())
    ray.kill(actor, no_restart=True)

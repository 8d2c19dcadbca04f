"""The single-process trainer: end to end on a tiny budget, seeded, logging."""

import numpy as np

from aec_dist.config import Config
from aec_dist.learner.trainer import Trainer
from aec_dist.logs import read_jsonl
from tests.unit.conftest import TINY


def test_same_seed_same_weights():
    a, b = Trainer(Config(seed=4, **TINY)), Trainer(Config(seed=4, **TINY))
    try:
        for _ in range(2):
            ma, mb = a.train_episode(), b.train_episode()
        np.testing.assert_array_equal(a.flat, b.flat)
        assert ma["losses/ae_magno"] == mb["losses/ae_magno"]
        assert a.version == 2 and a.episodes == 2
    finally:
        a.close()
        b.close()


def test_run_logs_losses_errors_and_speed(tiny_run):
    assert tiny_run.last_test["episode"] == 4 and set(tiny_run.last_test) >= {"pan", "tilt", "vergence"}
    records = list(read_jsonl(tiny_run.dir / "metrics.jsonl"))
    train = [r for r in records if "losses/ae_parvo" in r]
    tests = [r for r in records if "errors/test_pan" in r]
    assert [r["step"] for r in train] == [1, 2, 3, 4]
    assert [r["step"] for r in tests] == [0, 2, 4]  # before training, every 2 episodes, at the end
    assert all(r["perf/update_s"] > 0 for r in train)
    assert any(p.name.startswith("events.out.tfevents") for p in (tiny_run.dir / "tensorboard").iterdir())


def test_averaged_weights_are_the_tested_policy_with_the_raw_ones_beside(tiny_run):
    from aec_dist.learner import checkpoint

    ckpt = checkpoint.load(tiny_run.dir)
    records = list(read_jsonl(tiny_run.dir / "metrics.jsonl"))
    periodic = [r for r in records if "errors/test_pan" in r]
    large = [r for r in records if "errors/large_test_pan" in r]
    assert [r["step"] for r in periodic] == [0, 2, 4] and [r["step"] for r in large] == [4]
    assert all("errors/test_raw_pan_ci_hi" in r for r in periodic) and "errors/large_test_raw_tilt" in large[0]
    assert ckpt.config.ema_decay == 0.9 and ckpt.averaged is not None
    assert not np.array_equal(ckpt.averaged, ckpt.weights)
    assert tiny_run.last_test["weights"] == "averaged" and tiny_run.last_test["large"]


def test_a_run_checkpointed_and_restored_is_the_run_bit_for_bit(tmp_path):
    """N/2 + 1 episodes, a checkpoint written and read back, then the run going on to N
    beside a new trainer restored from the checkpoint playing the same episodes: the same
    weights, Adam state, averaged weights, replay buffer, streams and logged losses, bit for
    bit (writing the checkpoint must not change the run either: the restored trainer would
    differ). The split falls inside a crop's four episodes (its texture is drawn again from
    the stream's state) and after the buffer has wrapped."""
    from aec_dist.learner import checkpoint

    config = Config(seed=5, **{**TINY, "buffer_size": 30, "eval_every": 0})  # wraps after 3 episodes
    n, half = 10, 6  # 6: the second of a crop's four episodes is next
    straight, log_a = Trainer(config), []
    try:
        for _ in range(half):
            straight.train_episode()
        checkpoint.save(straight.checkpoint(), tmp_path / "half.pt")
        for _ in range(n - half):
            log_a.append(straight.train_episode())
        expected = straight.checkpoint()
    finally:
        straight.close()
    restored, log_b = Trainer(config), []
    try:
        restored.restore(checkpoint.load(tmp_path / "half.pt"))
        for _ in range(n - half):
            log_b.append(restored.train_episode())
        got = restored.checkpoint()
    finally:
        restored.close()
    np.testing.assert_array_equal(got.weights, expected.weights)
    np.testing.assert_array_equal(got.averaged, expected.averaged)
    assert got.adam["step"] == expected.adam["step"] == n and got.version == n
    for key in ("exp_avg", "exp_avg_sq"):
        np.testing.assert_array_equal(got.adam[key].numpy(), expected.adam[key].numpy())
    for key, value in expected.replay[0].items():
        np.testing.assert_array_equal(got.replay[0][key], value)
    assert got.streams == expected.streams
    assert len(log_b) == n - half
    for a, b in zip(log_a, log_b):
        assert {k: v for k, v in a.items() if k.startswith(("losses/", "errors/", "rewards/", "episode/"))} == {
            k: v for k, v in b.items() if k.startswith(("losses/", "errors/", "rewards/", "episode/"))}


def test_a_restored_checkpoint_without_streams_draws_new_episodes(tmp_path):
    """A distributed run's checkpoint holds no trainer streams: the continuation's stream is
    keyed on the episode count, so its crops are not the run's first ones again (two
    episodes show one crop in two turns: a crop drawn again would show the same name)."""
    config = Config(seed=5, **{**TINY, "eval_every": 0})
    a = Trainer(config)
    try:
        firsts = [a.train_episode()["episode/crop"] for _ in range(2)]
        ckpt = a.checkpoint()
    finally:
        a.close()
    ckpt.streams = {}
    b = Trainer(config)
    try:
        b.restore(ckpt)
        again = [b.train_episode()["episode/crop"] for _ in range(2)]
    finally:
        b.close()
    assert again != firsts

"""The single-process trainer: end to end on a tiny budget, seeded, logging."""

import numpy as np

from aec_dist.config import Config
from aec_dist.learner.trainer import Trainer
from aec_dist.logs import read_jsonl, run_logger

TINY = dict(batch_size=20, buffer_size=100, eval_stimuli=1, eval_large_stimuli=1, eval_every=2, torch_threads=1)


def test_same_seed_same_weights():
    a, b = Trainer(Config(seed=4, **TINY)), Trainer(Config(seed=4, **TINY))
    try:
        for _ in range(3):
            ma, mb = a.train_episode(), b.train_episode()
        np.testing.assert_array_equal(a.flat, b.flat)
        assert ma["losses/ae_magno"] == mb["losses/ae_magno"]
        assert a.version == 3 and a.episodes == 3
    finally:
        a.close()
        b.close()


def test_run_logs_losses_errors_and_speed(tmp_path):
    logger = run_logger(tmp_path, tensorboard=True)
    trainer = Trainer(Config(seed=1, **TINY), logger)
    try:
        result = trainer.run(episodes=4, progress=False)
    finally:
        trainer.close()
        logger.close()
    assert result["episode"] == 4 and set(result) >= {"pan", "tilt", "vergence"}
    records = list(read_jsonl(tmp_path / "metrics.jsonl"))
    train = [r for r in records if "losses/ae_parvo" in r]
    tests = [r for r in records if "errors/test_pan" in r]
    assert [r["step"] for r in train] == [1, 2, 3, 4]
    assert [r["step"] for r in tests] == [0, 2, 4]  # before training, every 2 episodes, at the end
    assert all(r["perf/update_s"] > 0 for r in train)
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tensorboard").iterdir())


def test_averaged_weights_are_the_tested_policy_with_the_raw_ones_beside(tmp_path):
    logger = run_logger(tmp_path, tensorboard=False)
    trainer = Trainer(Config(seed=2, ema_decay=0.9, eval_raw=True, **TINY), logger)
    try:
        trainer.run(episodes=4, progress=False)
        ckpt = trainer.checkpoint()
    finally:
        trainer.close()
        logger.close()
    records = list(read_jsonl(tmp_path / "metrics.jsonl"))
    periodic = [r for r in records if "errors/test_pan" in r]
    large = [r for r in records if "errors/large_test_pan" in r]
    assert [r["step"] for r in periodic] == [0, 2, 4] and [r["step"] for r in large] == [4]
    assert all("errors/test_raw_pan_ci_hi" in r for r in periodic) and "errors/large_test_raw_tilt" in large[0]
    assert ckpt.averaged is not None and not np.array_equal(ckpt.averaged, ckpt.weights)
    assert trainer.last_test["weights"] == "averaged" and trainer.last_test["large"]

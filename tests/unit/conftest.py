import json
from dataclasses import dataclass
from pathlib import Path

import pytest

from aec_dist.config import Config
from aec_dist.learner.trainer import Trainer
from aec_dist.logs import run_logger

TINY = dict(batch_size=20, buffer_size=100, eval_stimuli=1, eval_large_stimuli=1, eval_every=2, torch_threads=1)


@dataclass
class TinyRun:
    dir: Path
    last_test: dict  # what Trainer.run returned: the final (large) test

    def own_test(self, weights: str = "averaged") -> dict:
        """The run's own final test of its averaged or raw weights (on the 1 stimulus of its
        large test), as test_error returned it and JSON holds it: a report's or a trial's test
        of the checkpoint's weights must be it."""
        test = self.last_test["raw"] if weights == "raw" else {
            k: v for k, v in self.last_test.items() if k not in ("weights", "large", "episode", "version", "raw")}
        return json.loads(json.dumps(test))


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory) -> TinyRun:
    """One 4-episode single-process run, logged to JSONL and TensorBoard and checkpointed:
    tests at 0, 2 and 4 and the large test at the end, of averaged weights (decay 0.9, so
    they differ from the raw ones after 4 updates) with the raw ones tested beside. The
    trainer's and the report's tests read this one run (~6 s) instead of making three."""
    run = tmp_path_factory.mktemp("tiny_run")
    logger = run_logger(run, tensorboard=True)
    trainer = Trainer(Config(seed=2, ema_decay=0.9, eval_raw=True, **TINY), logger)
    try:
        last_test = trainer.run(episodes=4, progress=False)
        trainer.save(run / "checkpoint.pt")
    finally:
        trainer.close()
        logger.close()
    return TinyRun(run, last_test)

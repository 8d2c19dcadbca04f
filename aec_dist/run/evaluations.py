"""A run's tests, driver side: two evaluators (the periodic tests of the curve, and the large
ones, each on its own actor so a long large test never delays the curve), their schedules,
the test in flight of each, and the final tests (the large one, the periodic value read off it)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from aec_dist.config import Config
from aec_dist.interfaces import Status, TestErrors
from aec_dist.learner import checkpoint
from aec_dist.run.state import EvalSchedule

KINDS = ("periodic", "large")


def last_tested(config: Config, status: Status, latest: TestErrors) -> int | None:
    """The episode of the last recorded test of a kind when the run continues from its own
    checkpoint (0: none recorded), else None: another run's checkpoint (--resume) starts a
    new curve, tested on the schedule."""
    own = Path(config.run_dir) / checkpoint.FILE_NAME
    if not status.restored_from or Path(status.restored_from).resolve() != own.resolve():
        return None
    return latest.episode if latest.available else 0


def final_eval_timeout(config: Config) -> float:
    """How long the final tests may take before the run gives up on them (the checkpoint is
    written first): generous, ~30 s per stimulus and weight set tested (a large test of 100
    stimuli takes ~11 min on a slow 2-core machine, ~4 with native bf16 and faster renders)."""
    weight_sets = 2 if config.ema_decay and config.eval_raw else 1
    return 600.0 + 30.0 * config.eval_large_stimuli * weight_sets


def final_parts(config: Config, node_cpus: float) -> int:
    """Processes the final large test is split over: the CPUs the run's workers hold (idle once
    training is over), at most the CPUs of the evaluators' node, at most MAX_FINAL_PARTS."""
    return max(1, min(MAX_FINAL_PARTS, int(node_cpus), int(config.workers * config.cpus_per_worker + 1e-9)))


MAX_FINAL_PARTS = 8


class Evaluations:
    def __init__(self, config: Config, server_name: str, run_id: str, node_id: str, status: Status,
                 node_cpus: float = 1.0):
        from aec_dist.actors import evaluator

        self.config = config
        self.actors = {kind: evaluator.create(config, server_name, run_id, node_id, kind) for kind in KINDS}
        self._helper_args = (server_name, run_id, node_id)
        self.parts = final_parts(config, node_cpus)
        """The final large test's processes: the large evaluator, the periodic one, and more helpers if need be."""
        self.schedules = {"periodic": EvalSchedule(config.eval_every, status.episodes,
                                                   last_tested(config, status, status.latest_test)),
                          "large": EvalSchedule(config.eval_large_every, status.episodes,
                                                last_tested(config, status, status.latest_large_test))}
        self.pending: dict[str, Any] = dict.fromkeys(KINDS)

    def poll(self, episodes: int, training: bool) -> None:
        """Collect a finished test (re-raising its error), start each kind's when it is due."""
        import ray

        for kind, schedule in self.schedules.items():
            pending = self.pending[kind]
            if pending is not None and ray.wait([pending], timeout=0)[0]:
                ray.get(pending)
                pending = self.pending[kind] = None
            if training and schedule.due(episodes, running=pending is not None):
                self.pending[kind] = self.actors[kind].evaluate.remote(large=kind == "large")

    def final(self, evaluate: bool, wait_s: float) -> dict[str, dict] | None:
        """After training: let the tests in flight end (wait_s if not evaluating), then, to
        evaluate, the large test, the last periodic one taken from its first stimuli
        ({kind: result}; raises RayError or TimeoutError if they fail)."""
        import ray

        timeout = final_eval_timeout(self.config)
        pending = [ref for ref in self.pending.values() if ref is not None]
        if pending:
            ray.wait(pending, num_returns=len(pending), timeout=timeout if evaluate else wait_s)
        if not evaluate:
            return None
        from aec_dist.actors import evaluator

        for k in range(len(self.actors), self.parts):  # the helpers beyond the two evaluators, started now
            self.actors[f"part-{k}"] = evaluator.create(self.config, *self._helper_args, kind=f"part-{k}")
        helpers = [actor for kind, actor in self.actors.items() if kind != "large"][: self.parts - 1]
        return ray.get(self.actors["large"].evaluate_final.remote(helpers), timeout=timeout)

    def shutdown(self) -> None:
        import ray

        for actor in self.actors.values():
            ray.kill(actor, no_restart=True)
        self.actors = {}

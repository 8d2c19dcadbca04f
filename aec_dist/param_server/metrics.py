"""Application metrics for the Ray dashboard / Prometheus (ray.util.metrics).

Recorded by the parameter server, which sees every episode; exported by the node's
metrics agent as ray_aec_* series, each tagged with the run id (and the worker,
reason, loss or joint where it matters).
"""

from __future__ import annotations

from ray.util import metrics

from aec_dist.interfaces import PushRecord
from aec_dist.sim.head import JOINTS

STALENESS_BOUNDARIES = [0.5, 1.5, 2.5, 3.5, 4.5, 8.5, 16.5, 32.5]


class RunMetrics:
    def __init__(self, run_id: str):
        self.tags = {"run": run_id}
        self._test: dict[str, float] = {}
        run = ("run",)
        self.episodes = metrics.Counter("aec_episodes_total", "Episodes whose gradient was applied",
                                        tag_keys=run + ("worker",))
        self.applied = metrics.Counter("aec_updates_applied_total", "Gradients applied", tag_keys=run)
        self.dropped = metrics.Counter("aec_updates_dropped_total", "Gradients dropped, by reason",
                                       tag_keys=run + ("reason",))
        self.staleness = metrics.Histogram("aec_gradient_staleness", "Versions between a gradient's weights and "
                                           "the server's when applied", boundaries=STALENESS_BOUNDARIES,
                                           tag_keys=run)
        self.version = metrics.Gauge("aec_weight_version", "Newest weight version", tag_keys=run)
        self.loss = metrics.Gauge("aec_loss", "Latest loss per pathway/scale and critic", tag_keys=run + ("loss",))
        self.train_error = metrics.Gauge("aec_train_error", "Absolute error at episode end (epsilon-greedy), "
                                         "px or px/iteration", tag_keys=run + ("joint", "worker"))
        self.test_error = metrics.Gauge("aec_test_error", "SPEC 9 test error, px or px/iteration",
                                        tag_keys=run + ("joint",))
        self.test_interval = metrics.Gauge("aec_test_error_interval", "Bounds of the test error's 90 % bootstrap "
                                           "interval over stimuli", tag_keys=run + ("joint", "bound"))
        self.test_within_1 = metrics.Gauge("aec_test_within_one", "Fraction of test runs ending within 1 (px, px/iteration)",
                                           tag_keys=run + ("joint",))
        self.rate = metrics.Gauge("aec_throughput", "Per second over the last 30 s", tag_keys=run + ("kind",))
        self.workers = metrics.Gauge("aec_workers", "Workers the run has (changed by a resize)", tag_keys=run)
        self.bound = metrics.Gauge("aec_staleness_bound", "Gradients staler than this are dropped", tag_keys=run)
        self.perturbation = metrics.Gauge("aec_perturbation", "Index of the --perturb change in force (-1: none)",
                                          tag_keys=run)

    def on_push(self, push: PushRecord) -> None:
        self.workers.set(push.workers, tags=self.tags)
        self.perturbation.set(push.perturbation, tags=self.tags)
        self.bound.set(push.bound, tags=self.tags)
        if not push.applied:
            self.dropped.inc(1, tags={**self.tags, "reason": str(push.reason)})
            return
        w = str(push.worker)
        self.episodes.inc(1, tags={**self.tags, "worker": w})
        self.applied.inc(1, tags=self.tags)
        self.staleness.observe(push.staleness, tags=self.tags)
        self.version.set(push.version, tags=self.tags)
        for key, value in push.summary.items():
            if key.startswith("losses/ae_") or key.startswith("losses/critic_"):
                self.loss.set(value, tags={**self.tags, "loss": key[len("losses/"):]})
        for j in JOINTS:
            if f"errors/train_{j}" in push.summary:
                self.train_error.set(push.summary[f"errors/train_{j}"], tags={**self.tags, "joint": j, "worker": w})
        for kind, value in push.rates.items():
            self.rate.set(value, tags={**self.tags, "kind": kind})
        # Set again with every push: Ray's exporter drops a gauge series not recorded within
        # its export window, and evaluations come minutes apart (the test error vanished
        # from a live run's endpoint between them).
        self._set_test()

    def on_test(self, stats: dict) -> None:
        """stats: the periodic test's statistics per joint (evaluation.summarise)."""
        self._test = {j: stats[j] for j in JOINTS}
        self._set_test()

    def _set_test(self) -> None:
        for j, s in self._test.items():
            tags = {**self.tags, "joint": j}
            self.test_error.set(s["mean"], tags=tags)
            self.test_within_1.set(s["within_1"], tags=tags)
            for bound in ("lo", "hi"):
                self.test_interval.set(s[f"ci_{bound}"], tags={**tags, "bound": bound})

"""What the parameter server accepts (Ray only to read shard refs): the staleness bound and the checks a
push must pass before it is applied; each refusal is a DropReason, counted and logged."""

from __future__ import annotations

import math

import numpy as np

from aec_dist.config import ConfigError
from aec_dist.interfaces import DropReason, Push
from aec_dist.param_server.modes import Mode

GRADIENTS = Mode("gradients")


def staleness_bound(max_staleness: int, workers: int) -> int:
    """The bound in force: max_staleness, or with -1 (the default) 3*workers+8.

    Why 3N+8: a worker has at most one push in flight. While the server keeps up, the
    other N-1 workers each push about once during one worker's cycle, so staleness is
    about N-1 (measured: mean 1.5 with 2 workers); when the server is the bottleneck,
    every worker's push waits in its queue and staleness approaches 2N (measured with
    benchmarks.scale: mean 125, p99 127 at 64 workers); N more covers uneven cycles and
    the publishing interval, +8 the bursts of a start or a server restart. Measured: no
    stale drop at any N run there (benchmarks/results/scale.json)."""
    return 3 * workers + 8 if max_staleness == -1 else max_staleness


def check_staleness_bound(max_staleness: int, workers: int, mode: Mode = GRADIENTS) -> None:
    """Refuse a bound that would drop most gradients: staleness is about workers-1, so a
    bound below that drops more than half of them (0 with N > 1 drops almost all). In
    learner mode no gradient is ever stale: any bound is fine."""
    if mode.can_be_stale and max_staleness != -1 and workers > 1 and max_staleness < workers - 1:
        raise ConfigError(
            f"max_staleness {max_staleness} with {workers} workers would drop most gradients (their staleness is "
            f"about workers-1 = {workers - 1}); leave it at -1 (3*workers+8 = {3 * workers + 8}) or give >= "
            f"{2 * workers}" + (" (0, the synchronous mode, is for 1 worker)" if max_staleness == 0 else ""))


def staleness_warning(max_staleness: int, workers: int, mode: Mode = GRADIENTS) -> str:
    """A warning for a bound that will drop some gradients in a normal run ("" if none; in
    learner mode there are no gradients to drop)."""
    if mode.can_be_stale and max_staleness != -1 and workers > 1 and max_staleness < 2 * workers:
        return (f"warning: max_staleness {max_staleness} is below 2*workers = {2 * workers}: expect some gradients "
                f"dropped as stale (the default, -1, is 3*workers+8 = {3 * workers + 8})")
    return ""


class StalenessBound:
    """The bound as the run's worker count changes (a resize): a gradient computed on
    `base_version` is judged by the most workers the run had since then (a gradient whose
    cycle began with 10 workers is as stale as theirs, even if the run has shrunk to 1)."""

    def __init__(self, max_staleness: int, workers: int):
        self.max_staleness = max_staleness
        self.workers = workers
        self._counts = [(0, workers)]  # (from version, worker count)

    def set_workers(self, version: int, workers: int) -> None:
        self.workers = workers
        self._counts = [*self._counts[-99:], (version, workers)]

    def __call__(self, base_version: int | None = None) -> int:
        n = self.workers
        if base_version is not None:
            before = [c for v, c in self._counts if v <= base_version]
            n = max([c for v, c in self._counts if v > base_version] + before[-1:] + [n])
        return staleness_bound(self.max_staleness, n)


def check_shard_refs(push: Push, shards: int) -> bool:
    """A sharded push carries one ObjectRef per shard and the gradient's largest magnitude."""
    import ray

    return (isinstance(push.gradient_refs, list) and len(push.gradient_refs) == shards
            and all(isinstance(r, ray.ObjectRef) for r in push.gradient_refs) and isinstance(push.gradient_max, float))


def check_magnitude(largest: float, max_gradient: float) -> DropReason | None:
    """Non-finite, or finite but so large that its square would overflow Adam's state (or nearly)."""
    if not math.isfinite(largest):
        return DropReason.NONFINITE
    if largest > max_gradient:
        return DropReason.TOO_LARGE
    return None


def largest(gradient: np.ndarray) -> float:
    return float(np.abs(gradient).max())

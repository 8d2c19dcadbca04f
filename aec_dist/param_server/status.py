"""The parameter server's Status, assembled from what the server copied under its lock and
what needs none (its recorder's history, its durability, its applier), and its throughput
over a rolling window."""

from __future__ import annotations

import collections
import os
from typing import TYPE_CHECKING

import numpy as np

from aec_dist.config import Config
from aec_dist.interfaces import CheckpointInfo, DropReason, Staleness, Status, TestErrors, Throughput

if TYPE_CHECKING:
    from aec_dist.param_server.server import ParameterServer

WRITER_STUCK_S = 300.0
"""One log record or checkpoint holding the writer this long is a writer error: the run stops."""
UPLOAD_STUCK_S = 900.0
"""One checkpoint copy to --storage taking this long is a writer error too (a hung storage)."""


class RateWindow:
    """Episodes and updates per second over the last window_s, from (time, episodes, updates) points."""

    def __init__(self, maxlen: int = 600):
        self.points: collections.deque[tuple[float, int, int]] = collections.deque(maxlen=maxlen)

    def add(self, now: float, episodes: int, updates: int) -> None:
        self.points.append((now, episodes, updates))

    def rates(self, now: float, window_s: float = 30.0) -> dict[str, float]:
        points = [p for p in self.points if now - p[0] <= window_s]
        if len(points) < 2 or points[-1][0] <= points[0][0]:
            return {"episodes_per_s": 0.0, "updates_per_s": 0.0}
        dt = points[-1][0] - points[0][0]
        return {"episodes_per_s": (points[-1][1] - points[0][1]) / dt,
                "updates_per_s": (points[-1][2] - points[0][2]) / dt}


def budget_reached(config: Config, episodes: int) -> bool:
    """Whether the run's --episodes are done (0: no budget, it runs until stopped)."""
    return bool(config.episodes and episodes >= config.episodes)


def assemble_status(server: ParameterServer, now: float, hist: dict, recent: list, counters: dict, version: int,
                    workers: dict, throughput: dict, bound: int) -> Status:
    """The server's Status from what status() copied under its lock, and what needs none."""
    history = server.recorder.snapshot()
    total = sum(hist.values())
    keys = {k for r in recent for k, v in r.items() if isinstance(v, (int, float))}
    latest = {key: float(np.mean([r[key] for r in recent if key in r])) for key in sorted(keys)}
    k = server.schedule.index_at(counters["episodes"])
    shards = server.applier.status()["shards"]
    config = server.config
    done = budget_reached(config, counters["episodes"])
    return Status(
        run_id=server.run_id, state="done" if done else "stopping" if server.stop_requested else "running",
        weight_version=version, updates_applied=counters["updates_applied"],
        updates_dropped={r: counters[f"dropped_{r}"] for r in DropReason}, episodes=counters["episodes"],
        episodes_target=config.episodes, workers=workers, throughput=Throughput(**throughput), latest=latest,
        latest_test=TestErrors.from_record(history["tests"][-1] if history["tests"] else None),
        latest_large_test=TestErrors.from_record(history["large_tests"][-1] if history["large_tests"] else None,
                                                 "large_test"),
        staleness=Staleness(mean=sum(s * v for s, v in hist.items()) / total if total else 0.0,
                            max=max(hist) if hist else 0, bound=bound, histogram=hist),
        last_checkpoint=CheckpointInfo(**server.durability.info()), updated_at=now,
        server_incarnation=server.incarnation, server_restarts=counters["restarts"], server_node_id=server.node,
        server_pid=os.getpid(), workers_target=server.bound.workers, writer_backlog=server.recorder.backlog(),
        # Little's law: pushes waiting = their mean wait x the rate they are taken at
        push_backlog=latest.get("perf/queue_s", 0.0) * throughput["updates_per_s"],
        mode=server.mode.name, perturbation=server.schedule.state(k).text(),
        perturbation_since=server.schedule.changes[k][0] if k >= 0 else 0, perturbation_index=k,
        learner_device=server.applier.device_text() if server.mode.learner else "",
        shard_versions=[shard["version"] for shard in shards], shards=shards,
        writer_error=(server.recorder.error or server.recorder.stuck(WRITER_STUCK_S)
                      or server.durability.stuck(UPLOAD_STUCK_S)),
        view_error=server.recorder.view_error,
        storage_error=server.durability.storage_error(), storage_lost=server.durability.ownership_lost(),
        restored_from=server.restored_from,
        counters={**counters, "checkpoints_superseded": server.recorder.superseded},
        restored_version=server.restored_version,
        log_gap=server.log_gap, started=server.started)

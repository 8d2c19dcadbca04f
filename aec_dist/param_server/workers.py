"""The parameter server's table of its workers: who pushed when, from where, how often each
restarted, which ones a resize removed (their next reply says stop)."""

from __future__ import annotations

import time
from typing import Any

from aec_dist.interfaces import WorkerStatus

HEARTBEAT_LOST_S = 60.0
"""A worker silent for this long is reported lost."""


class WorkerTable:
    def __init__(self):
        self.rows: dict[int, dict[str, Any]] = {}
        self.removed: set[int] = set()

    def row(self, worker: int) -> dict[str, Any]:
        return self.rows.setdefault(worker, {"episodes": 0, "restarts": 0, "node": "", "pid": 0})

    def heartbeat(self, worker: int, now: float) -> dict[str, Any]:
        row = self.row(worker)
        row["last_heartbeat"] = now
        return row

    def register(self, worker: int, node: str, pid: int, restarts: int, restored: int) -> int:
        """A worker (re)starting; `restarts` is the count it knew (for a server that restarted
        since). Returns its restart count."""
        row = self.row(worker)
        if row.get("pid") not in (None, 0, pid):
            row["restarts"] += 1
        row["restarts"] = max(row["restarts"], restarts)  # a push may have made the entry first
        row.update(node=node, pid=pid, last_heartbeat=time.time(), state="removed" if worker in self.removed
                   else "running", restored_transitions=restored)
        return row["restarts"]

    def applied(self, worker: int, staleness: int) -> None:
        row = self.row(worker)
        row["episodes"] += 1
        row["last_staleness"] = staleness

    def stopped(self, worker: int) -> None:
        """Its last reply said stop (the run is over): it is not lost when it falls silent."""
        row = self.row(worker)
        if row.get("state", "running") == "running":
            row["state"] = "stopped"

    def remove(self, workers: list[int]) -> None:
        self.removed = set(workers)
        for i in workers:
            if i in self.rows:
                self.rows[i]["state"] = "removed"

    def view(self, now: float) -> dict[int, WorkerStatus]:
        """Each one's status: its state (running, "lost" after HEARTBEAT_LOST_S of silence, removed,
        stopped) and heartbeat age."""
        out = {}
        for i, w in sorted(self.rows.items()):
            age = now - w.get("last_heartbeat", now)
            state = w.get("state", "running")
            out[i] = WorkerStatus(index=i, state="lost" if age > HEARTBEAT_LOST_S and state == "running" else state,
                                  node_id=w.get("node", ""), pid=w.get("pid", 0), episodes=w["episodes"],
                                  last_staleness=w.get("last_staleness", 0), last_heartbeat=w.get("last_heartbeat", 0.0),
                                  heartbeat_age_s=age, restarts=w["restarts"],
                                  restored_transitions=w.get("restored_transitions", 0))
        return out

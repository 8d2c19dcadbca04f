"""The launcher's view of its run, without Ray: the run's state under one lock, each
worker's health (lost, and why; back; restarting in a loop), and when to evaluate.

The launcher feeds these with what it polls (the parameter server's worker table, the
cluster's live nodes) and acts on what they say; being pure, they are tested alone.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

HEARTBEAT_LOST_S = 60.0
"""A worker silent for this long is lost (the parameter server's status says so too)."""


class CrashLoop(RuntimeError):
    """A worker restarted too often too fast: the run fails rather than look alive."""


@dataclass
class WorkerHealth:
    """Events about the workers, one line each, from successive worker tables.

    A worker's table entry (the parameter server's): state ("running", or "lost" after
    HEARTBEAT_LOST_S of silence), node, pid, restarts, restored_transitions,
    heartbeat_age_s. A node that died is reported at once, even when Ray restarted the
    worker elsewhere before this poll saw it (every node a worker ran on is remembered)."""

    crash_loop_restarts: int = 5
    crash_loop_window_s: float = 300.0
    losses: dict[int, str] = field(default_factory=dict)
    """Why each worker was last lost (kept after it is back)."""
    _nodes: dict[int, set[str]] = field(default_factory=dict)
    _dead_reported: dict[int, set[str]] = field(default_factory=dict)
    _restarts: dict[int, int] = field(default_factory=dict)
    _restart_times: dict[int, deque] = field(default_factory=dict)
    _lost: set[int] = field(default_factory=set)

    def update(self, workers: dict[int, dict[str, Any]], alive_nodes: set[str], now: float | None = None
               ) -> list[str]:
        """Annotate `workers` (state, last_loss) and return the new events. Raises
        CrashLoop when a worker restarted crash_loop_restarts times within the window."""
        now = time.time() if now is None else now
        clock = time.strftime("%H:%M:%S", time.localtime(now))
        events = []
        for i, w in sorted(workers.items()):
            if w.get("state") == "removed":  # by a resize: not a loss
                continue
            node = w.get("node", "")
            seen = self._nodes.setdefault(i, set())
            if node:
                seen.add(node)
            for dead in sorted(seen - alive_nodes - self._dead_reported.get(i, set())):
                self._dead_reported.setdefault(i, set()).add(dead)
                self.losses[i] = f"its node {dead[:12]} died at {clock}"
                self._lost.add(i)
                events.append(f"worker {i} lost: {self.losses[i]}")
            if node and node not in alive_nodes:
                w["state"] = "lost"
            silent = w.get("heartbeat_age_s", 0.0) > HEARTBEAT_LOST_S
            if silent and node in alive_nodes and i not in self._lost:
                self.losses[i] = f"no heartbeat for {w['heartbeat_age_s']:.0f} s at {clock}"
                self._lost.add(i)
                events.append(f"worker {i} lost: {self.losses[i]}")
            if silent:
                w["state"] = "lost"
            restarts = int(w.get("restarts", 0))
            if restarts > self._restarts.get(i, restarts):
                times = self._restart_times.setdefault(i, deque())
                times.extend([now] * (restarts - self._restarts[i]))
                while times and now - times[0] > self.crash_loop_window_s:
                    times.popleft()
                why = self.losses.get(i, "its process died")
                events.append(f"worker {i} back (restart {restarts}, pid {w.get('pid')}): lost its episode in "
                              f"flight; replay buffer restored from the server ({w.get('restored_transitions', 0)} "
                              f"transitions)")
                self._lost.discard(i)
                if len(times) >= self.crash_loop_restarts:
                    raise CrashLoop(f"worker {i} restarted {len(times)} times in {self.crash_loop_window_s:.0f} s "
                                    f"(last lost: {why})")
            elif i in self._lost and w.get("state") == "running" and not silent and node in alive_nodes:
                events.append(f"worker {i} back on node {node[:12]}")
                self._lost.discard(i)
            self._restarts[i] = restarts
            if i in self.losses:
                w["last_loss"] = self.losses[i]
        return events


class EvalSchedule:
    """An evaluation every `every` episodes (0: none), one at a time: one that falls due
    while another runs starts when it ends, at the episode count it then has."""

    def __init__(self, every: int, episodes: int = 0):
        self.every = every
        self.next = self._after(episodes)

    def _after(self, episodes: int) -> int | None:
        return (episodes // self.every + 1) * self.every if self.every else None

    def due(self, episodes: int, running: bool) -> bool:
        """Whether to start one now (and if so, the next one is scheduled)."""
        if self.next is None or running or episodes < self.next:
            return False
        self.next = self._after(episodes)
        return True


class RunState:
    """The launcher's state, shared with the gRPC service's threads: one lock over it all."""

    STATES = ("starting", "running", "stopping", "done", "stopped", "failed")

    def __init__(self):
        self._lock = threading.Lock()
        self.state = "starting"
        self.stop_reason = ""
        self.error = ""
        self.status: dict[str, Any] = {}
        self.status_time = 0.0
        self.final_test: dict | None = None
        """The final large test (the run's result); final_periodic_test the curve's last point."""
        self.final_periodic_test: dict | None = None

    def set(self, **changes: Any) -> None:
        if "state" in changes and changes["state"] not in self.STATES:
            raise ValueError(f"unknown run state {changes['state']!r}")
        with self._lock:
            for key, value in changes.items():
                setattr(self, key, value)

    def request_stop(self, reason: str) -> bool:
        """The first reason wins; True if this call asked first."""
        with self._lock:
            if self.stop_reason:
                return False
            self.stop_reason = reason
            return True

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {**self.status, "run_state": self.state, "status_time": self.status_time,
                    "stop_reason": self.stop_reason, "final_test": self.final_test, "error": self.error}

"""The launcher's view of its run, without Ray: the run's state under one lock, the
workers' and the parameter server's health (lost, and why; back; restarting in a loop),
and when to evaluate.

The launcher feeds these with what it polls (the parameter server's status, the cluster's
live nodes) and acts on what they say; being pure, they are tested alone.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from aec_dist.interfaces import Status, WorkerStatus
from aec_dist.param_server.workers import HEARTBEAT_LOST_S


class CrashLoop(RuntimeError):
    """A worker or the parameter server restarted too often too fast: the run fails rather
    than look alive."""


@dataclass
class WorkerHealth:
    """Events about the workers, one line each, from successive worker tables.

    The parameter server's WorkerStatus table: state ("running", "stopped", "removed", or
    "lost" after HEARTBEAT_LOST_S of silence), node, pid, restarts, restored transitions, heartbeat
    age. A node that died is reported at once, even when Ray restarted the worker
    elsewhere before this poll saw it (every node a worker ran on is remembered)."""

    crash_loop_restarts: int = 5
    crash_loop_window_s: float = 300.0
    max_restarts: int = 1000
    """A worker's restarts in all that fail the run (RLlib's max_num_env_runner_restarts)."""
    losses: dict[int, str] = field(default_factory=dict)
    """Why each worker was last lost (kept after it is back)."""
    _nodes: dict[int, set[str]] = field(default_factory=dict)
    _dead_reported: dict[int, set[str]] = field(default_factory=dict)
    _restarts: dict[int, int] = field(default_factory=dict)
    _restart_times: dict[int, deque] = field(default_factory=dict)
    _lost: set[int] = field(default_factory=set)

    def update(self, workers: dict[int, WorkerStatus], alive_nodes: set[str], now: float | None = None
               ) -> list[str]:
        """Annotate `workers` (state, last_loss) and return the new events. Raises
        CrashLoop when a worker restarted crash_loop_restarts times within the window."""
        now = time.time() if now is None else now
        clock = time.strftime("%H:%M:%S", time.localtime(now))
        events = []
        for i, w in sorted(workers.items()):
            if w.state in ("removed", "stopped"):  # by a resize, or the run is over: not a loss
                continue
            node = w.node_id
            seen = self._nodes.setdefault(i, set())
            if node:
                seen.add(node)
            for dead in sorted(seen - alive_nodes - self._dead_reported.get(i, set())):
                self._dead_reported.setdefault(i, set()).add(dead)
                self.losses[i] = f"its node {dead[:12]} died at {clock}"
                self._lost.add(i)
                events.append(f"worker {i} lost: {self.losses[i]}")
            if node and node not in alive_nodes:
                w.state = "lost"
            silent = w.heartbeat_age_s > HEARTBEAT_LOST_S
            if silent and node in alive_nodes and i not in self._lost:
                self.losses[i] = f"no heartbeat for {w.heartbeat_age_s:.0f} s at {clock}"
                self._lost.add(i)
                events.append(f"worker {i} lost: {self.losses[i]}")
            if silent:
                w.state = "lost"
            restarts = int(w.restarts)
            if restarts > self._restarts.get(i, restarts):
                times = self._restart_times.setdefault(i, deque())
                times.extend([now] * (restarts - self._restarts[i]))
                while times and now - times[0] > self.crash_loop_window_s:
                    times.popleft()
                why = self.losses.get(i, "its process died")
                events.append(f"worker {i} back (restart {restarts}, pid {w.pid}): lost its episode in flight; "
                              f"replay buffer restored from the server ({w.restored_transitions} transitions)")
                self._lost.discard(i)
                if len(times) >= self.crash_loop_restarts:
                    raise CrashLoop(f"worker {i} restarted {len(times)} times in {self.crash_loop_window_s:.0f} s "
                                    f"(last lost: {why})")
                if restarts >= self.max_restarts:
                    raise CrashLoop(f"worker {i} restarted {restarts} times, its budget (last lost: {why})")
            elif i in self._lost and w.state == "running" and not silent and node in alive_nodes:
                events.append(f"worker {i} back on node {node[:12]}")
                self._lost.discard(i)
            self._restarts[i] = restarts
            if i in self.losses:
                w.last_loss = self.losses[i]
        return events


@dataclass
class ServerHealth:
    """The parameter server's restarts, from successive statuses: one line per restart (from
    which checkpoint, what was lost), and CrashLoop when it restarts crash_loop_restarts
    times within the window (an OOM kill on a starved node repeats forever otherwise)."""

    crash_loop_restarts: int = 5
    crash_loop_window_s: float = 300.0
    no_progress_restarts: int = 3
    """Restarts in a row from the same checkpoint version (a server killed at every save, however
    slowly) that fail the run."""
    max_restarts: int = 100
    """Restarts in all that fail the run (RLlib keeps such a budget for its runners)."""
    _last: Status | None = None
    _times: deque = field(default_factory=deque)
    _same_version: int = 0
    _restarts: int = 0
    _last_restored: int = -1

    def update(self, status: Status, now: float | None = None) -> list[str]:
        now = time.time() if now is None else now
        last, self._last = self._last, status
        if last is None or status.server_incarnation == last.server_incarnation:
            return []
        self._restarts += 1
        self._same_version = (self._same_version + 1 if self._same_version and status.restored_version
                              == self._last_restored else 1)
        self._last_restored = status.restored_version
        self._times.append(now)
        while self._times and now - self._times[0] > self.crash_loop_window_s:
            self._times.popleft()
        source = (f"from the checkpoint at version {status.weight_version}" if status.restored_from
                  else "from version 0 (no checkpoint written yet)")
        lost = max(0, last.weight_version - status.weight_version)
        dropped = status.updates_dropped.get("restart", 0) - last.updates_dropped.get("restart", 0)
        line = (f"parameter server restarted (restart {status.server_restarts}, pid {status.server_pid}) {source}: "
                f"{lost} updates lost since, {max(0, dropped)} pushes dropped (computed on the lost weights)"
                + (f"; its log had lost the last {status.log_gap} episodes" if status.log_gap else ""))
        if len(self._times) >= self.crash_loop_restarts:
            raise CrashLoop(f"the parameter server restarted {len(self._times)} times in "
                            f"{self.crash_loop_window_s:.0f} s (last: {line})")
        if self._same_version >= self.no_progress_restarts:
            raise CrashLoop(f"the parameter server restarted {self._same_version} times in a row from the checkpoint "
                            f"at version {status.restored_version}, making no progress between (last: {line})")
        if self._restarts >= self.max_restarts:
            raise CrashLoop(f"the parameter server restarted {self._restarts} times, its budget (last: {line})")
        return [line]


class EvalSchedule:
    """An evaluation every `every` episodes (0: none), one at a time: one that falls due
    while another runs starts when it ends, at the episode count it then has."""

    def __init__(self, every: int, episodes: int = 0, last_tested: int | None = None):
        """last_tested: in a run restored from its own checkpoint, the episode of its last
        recorded test (0: none). A test still running when the run stopped was lost with it;
        if one fell due at or before the checkpoint and none is recorded since, it is due now."""
        self.every = every
        self.next = self._after(episodes)
        if every and last_tested is not None and episodes >= every and last_tested < episodes // every * every:
            self.next = episodes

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

    def __init__(self, run_id: str = "", config: dict[str, Any] | None = None):
        self._lock = threading.Lock()
        self.run_id, self.config = run_id, config or {}
        """config: the run's persistable fields (Config.persistable: never the token)."""
        self.state = "starting"
        self.stop_reason = ""
        self.error = ""
        self.status = Status()
        """The parameter server's latest status."""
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

    def snapshot(self) -> Status:
        """The run's status as the gRPC service serves it: the server's, with the run's own state."""
        with self._lock:
            return dataclasses.replace(self.status, run_id=self.run_id, state=self.state, config=dict(self.config),
                                       stop_reason=self.stop_reason, error=self.error, updated_at=self.status_time)

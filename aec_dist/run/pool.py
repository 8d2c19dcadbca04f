"""The run's simulator workers and the CPUs reserved for them: placed at start, added and
removed by a resize, retired once a removed one has pushed its last episode."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

from aec_dist.config import Config, worker_cpus

REMOVE_TIMEOUT_S = 60.0
"""A worker removed by a resize gets this long to finish its push before being killed."""


class PlacementError(RuntimeError):
    """The CPUs asked for could not be reserved: the message says how many are free."""


@dataclass
class WorkerSlot:
    """One worker actor of the run and the CPU reserved for it: a bundle of the start-up
    placement group (kept for the run: a removed start-up worker's CPU is reused first by
    a later resize), or a placement group of its own (added by a resize, removed with it)."""

    index: int
    actor: Any
    run_ref: Any
    placement_group: Any
    bundle: int
    own_group: bool
    removing_since: float | None = None


class WorkerPool:
    def __init__(self, config: Config, server_name: str, run_id: str, reserved: Any = None):
        """reserved: a placement group made by the caller (a sweep's trial): bundle i is
        worker i's CPU; its size is fixed."""
        self.config, self.server_name, self.run_id, self.reserved = config, server_name, run_id, reserved
        self.placement_group = None
        self.slots: dict[int, WorkerSlot] = {}
        self.free_bundles: list[int] = []  # of the start-up group, from removed workers
        self.removed: list[int] = []
        self.lock = threading.RLock()  # the gRPC thread resizes while the main thread polls

    def place(self) -> None:
        """Reserve the start-up workers' CPUs (spread over the nodes), or raise PlacementError."""
        import ray
        from ray.util.placement_group import placement_group, remove_placement_group

        cfg = self.config
        if self.reserved is not None:
            return
        self.placement_group = placement_group([{"CPU": worker_cpus(cfg.cpus_per_worker)}] * cfg.workers,
                                               strategy="SPREAD")
        if not self.placement_group.wait(timeout_seconds=cfg.placement_timeout_s):
            free = ray.available_resources().get("CPU", 0)
            remove_placement_group(self.placement_group)
            self.placement_group = None
            raise PlacementError(f"could not place {cfg.workers} workers within {cfg.placement_timeout_s:.0f} s: "
                                 f"{free:g} of {ray.cluster_resources().get('CPU', 0):g} CPUs are free (other jobs "
                                 f"hold the rest)")

    def start(self) -> None:
        """The start-up workers, indices 0..workers-1, one per bundle."""
        with self.lock:
            for i in range(self.config.workers):
                self._add(i, self.reserved or self.placement_group, i, own_group=False)

    def _add(self, index: int, group, bundle: int, own_group: bool) -> None:
        from aec_dist.actors import worker

        actor = worker.create(self.config, index, self.server_name, group, bundle, self.run_id)
        self.slots[index] = WorkerSlot(index, actor, actor.run.remote(), group, bundle, own_group)

    def active(self) -> list[int]:
        with self.lock:
            return sorted(i for i, s in self.slots.items() if s.removing_since is None)

    def runs(self, active_only: bool = False) -> list:
        with self.lock:
            return [s.run_ref for s in self.slots.values() if not active_only or s.removing_since is None]

    def reserve(self, needed: int) -> list[tuple[Any, int, bool]]:
        """A CPU for each of `needed` new workers: freed bundles of the start-up group first,
        then a placement group each; all or nothing (PlacementError, nothing kept) within
        placement_timeout_s, at once without --wait-for-nodes when too few CPUs are free."""
        import ray
        from ray.util.placement_group import placement_group, remove_placement_group

        with self.lock:  # (only retirements add to them while this resize runs)
            reusable = min(needed, len(self.free_bundles))
        fresh = needed - reusable
        free = ray.available_resources().get("CPU", 0)
        total = ray.cluster_resources().get("CPU", 0)
        each = worker_cpus(self.config.cpus_per_worker)
        if fresh * each > free + 1e-9 and not self.config.wait_for_nodes:
            raise PlacementError(f"no CPU for {fresh} more workers: {free:g} of {total:g} CPUs are free (each worker "
                                 f"needs {each:g}; on an autoscaling cluster launch with --wait-for-nodes)")
        groups = [placement_group([{"CPU": each}]) for _ in range(fresh)]
        deadline = time.time() + self.config.placement_timeout_s
        if not all(g.wait(timeout_seconds=max(0.0, deadline - time.time())) for g in groups):
            for g in groups:
                remove_placement_group(g)
            raise PlacementError(f"no CPU for {fresh} more workers within {self.config.placement_timeout_s:.0f} s "
                                 f"({ray.available_resources().get('CPU', 0):g} of "
                                 f"{ray.cluster_resources().get('CPU', 0):g} CPUs free)")
        with self.lock:
            reused = self.free_bundles[:reusable]
            del self.free_bundles[:reusable]
        return [(self.placement_group, b, False) for b in reused] + [(g, 0, True) for g in groups]

    def release(self, reserved: list[tuple[Any, int, bool]]) -> None:
        """Give back a reservation that was not used (a resize that failed after reserving)."""
        from ray.util.placement_group import remove_placement_group

        with self.lock:
            for group, bundle, own in reserved:
                if own:
                    remove_placement_group(group)
                else:
                    self.free_bundles.append(bundle)

    def grow(self, reserved: list[tuple[Any, int, bool]]) -> list[int]:
        """Start a worker in each reserved CPU, with new indices (so their own seed streams)."""
        with self.lock:
            first = max([*self.slots, *self.removed, -1]) + 1
            added = []
            for index, (group, bundle, own) in zip(range(first, first + len(reserved)), reserved):
                self._add(index, group, bundle, own_group=own)
                added.append(index)
            return added

    def mark_removed(self, indices: list[int]) -> None:
        """These (the newest) stop after their push in flight: the server's next reply says so."""
        with self.lock:
            for i in indices:
                self.slots[i].removing_since = time.time()
            self.removed += indices

    def retire_finished(self) -> list[tuple[int, str]]:
        """Free the removed workers whose run ended (or that ignored the stop for too long);
        returns (index, what happened) for each."""
        import ray
        from ray.util.placement_group import remove_placement_group

        retired = []
        with self.lock:
            for i, slot in sorted(self.slots.items()):
                if slot.removing_since is None:
                    continue
                done = bool(ray.wait([slot.run_ref], timeout=0)[0])
                if not done and time.time() - slot.removing_since < REMOVE_TIMEOUT_S:
                    continue
                try:
                    played = ray.get(slot.run_ref) if done else None
                except ray.exceptions.RayError as e:  # it failed on its way out: it is removed all the same
                    played = f"failed: {type(e).__name__}"
                ray.kill(slot.actor, no_restart=True)
                if slot.own_group:
                    remove_placement_group(slot.placement_group)
                else:
                    self.free_bundles.append(slot.bundle)
                del self.slots[i]
                retired.append((i, f"stopped after its last push ({played} episodes in this process)" if done
                                else f"killed after {REMOVE_TIMEOUT_S:.0f} s without finishing its push"))
        return retired

    def shutdown(self) -> None:
        import ray
        from ray.util.placement_group import remove_placement_group

        with self.lock:
            slots = list(self.slots.values())
        for slot in slots:
            ray.kill(slot.actor, no_restart=True)
            if slot.own_group:
                remove_placement_group(slot.placement_group)
        if self.placement_group is not None:
            remove_placement_group(self.placement_group)

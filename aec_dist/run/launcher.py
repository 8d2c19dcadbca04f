"""The driver-side owner of one run: creates its actors (parameter server, evaluators,
worker pool), polls them (health, evaluations, resizes retiring), answers the control
calls, and stops them. It prints nothing: what happens becomes events, which the console
shows. Its state is a RunState (one lock, read by the gRPC service's threads)."""

from __future__ import annotations

import collections
import threading
import time
import uuid
from typing import Any

from aec_dist.config import MAX_WORKERS, Config, ConfigError
from aec_dist.interfaces import Status
from aec_dist.learner.precision import resolve_precision
from aec_dist.param_server.modes import mode_of
from aec_dist.param_server.policy import check_staleness_bound, staleness_bound, staleness_warning
from aec_dist.run.evaluations import Evaluations
from aec_dist.run.placement import LaunchError, check_capacity, check_memory, free_memory, node_resource, with_learner_device
from aec_dist.run.pool import PlacementError, WorkerPool
from aec_dist.run.record import write_run_json
from aec_dist.run.resume import Continuation
from aec_dist.run.state import RunState, ServerHealth, WorkerHealth

STOP_TIMEOUT_S = 20.0
"""After a stop request, workers get this long to finish their episode before being killed."""
STATUS_TIMEOUT_S = 60.0
CHECKPOINT_TIMEOUT_S = 120.0


class ResizeError(ValueError):
    """A resize that cannot be done (bad count, no free CPU): the run goes on unchanged."""


class Launcher:
    def __init__(self, config: Config, run_id: str | None = None, reserved: Any = None,
                 continuation: Continuation | None = None, command: str = ""):
        self.config, self.command = config, command
        """command: the command line that started the run, for run.json."""
        self.continuation = continuation
        """What a --resume continues (resume.plan): recorded in run.json; None for a fresh run,
        or a sweep trial restored from its own checkpoint (its stored definition is the trial's)."""
        self.reserved = reserved
        """A placement group reserved for the run by its caller (a sweep's trial): bundle i is
        worker i's CPU, and in learner mode bundle `workers` is the server's; fixed size."""
        self.run_id = run_id or uuid.uuid4().hex[:12]
        self.run = RunState(self.run_id, config.persistable())
        self.health, self.server_health = WorkerHealth(), ServerHealth()
        self.server = self.pool = self.evaluations = None
        self.events: collections.deque[str] = collections.deque()
        """Lines for the console: workers lost and back, the server restarted, resizes, perturbations."""
        self._resize_lock = threading.Lock()
        self._perturbation_seen = -1
        self._superseded = 0
        self._told = ""  # the server incarnation last told the worker count

    # --- start ---
    def start(self) -> None:
        import ray

        from aec_dist.param_server import actor

        if self.reserved is None:  # (a sweep resolves its trials' device when it reserves their resources)
            self.config = with_learner_device(self.config)
            self.run.config = self.config.persistable()
        cfg = self.config
        if self.reserved is None:
            check_capacity(cfg, ray.cluster_resources().get("CPU", 0))
        learner = mode_of(cfg).server_cpus(cfg)
        node = ray.get_runtime_context().get_node_id()
        try:
            check_memory(cfg, cfg.workers, free_memory())
        except ConfigError as e:
            raise LaunchError(str(e)) from None
        name = actor.actor_name(self.run_id)
        self.pool = WorkerPool(cfg, name, self.run_id, self.reserved)
        try:
            if not learner:
                self.pool.place()
            write_run_json(cfg, self.run_id, self.continuation, resolve_precision(cfg.precision), self.command)
            # in learner mode the server takes its CPUs on this node (the run directory's) first
            self.server = actor.create(cfg, self.run_id, cfg.resume, node,
                                        bundle=(self.reserved, cfg.workers) if learner and self.reserved else None)
            try:
                status = ray.get(self.server.status.remote(), timeout=STATUS_TIMEOUT_S if not learner
                                 else max(STATUS_TIMEOUT_S, cfg.placement_timeout_s))
            except ray.exceptions.GetTimeoutError:
                raise LaunchError(f"the learner could not start: it needs {learner} free CPU(s)"
                                  + (" and a free GPU" if mode_of(cfg).server_gpus(cfg) else "")
                                  + " on the launcher's node, where the run directory is") from None
            if learner:
                self.pool.place()
        except PlacementError as e:
            raise LaunchError(str(e)) from None
        self._seen(status)
        self.evaluations = Evaluations(cfg, name, self.run_id, node, status, node_cpus=node_resource(node, "CPU"))
        self.pool.start()

    def _seen(self, status: Status) -> None:
        self.server_health.update(status)
        self.run.set(status=status, status_time=time.time())

    # --- resize (a control call: the gRPC service's thread) ---
    def resize(self, count: int) -> dict:
        """Add or remove workers while the run trains. New workers take new indices (so
        their own seed streams); removed ones are the newest, each stopping after its push
        in flight is handled (its next reply says stop). All or nothing: a resize that fails
        changes nothing (ResizeError)."""
        if not 1 <= count <= MAX_WORKERS:
            raise ResizeError(f"workers must be in [1, {MAX_WORKERS}], got {count}")
        if self.server is None or self.run.state != "running":
            raise ResizeError(f"the run is not training (it is {self.run.state})")
        if self.reserved is not None:
            raise ResizeError("this run's CPUs are a sweep trial's reservation: its worker count is fixed")
        try:
            check_staleness_bound(self.config.max_staleness, count, mode_of(self.config))
            check_memory(self.config, count - len(self.pool.active()), free_memory())  # the new ones
        except ConfigError as e:
            raise ResizeError(str(e)) from None
        with self._resize_lock:  # one resize at a time; polls go on while it waits for CPUs
            return self._resize(count)

    def _resize(self, count: int) -> dict:
        import ray

        active = self.pool.active()
        before, added, removed = len(active), [], []
        try:
            reserved = self.pool.reserve(count - before) if count > before else []  # all or nothing, first
        except PlacementError as e:
            raise ResizeError(str(e)) from None
        try:
            if count < before:
                removed = active[count - before:][::-1]
                # the server first: if it cannot be told, nothing changed
                ray.get(self.server.set_workers.remote(len(self.pool.slots), [*self.pool.removed, *removed]),
                        timeout=STATUS_TIMEOUT_S)
                self.pool.mark_removed(removed)
            elif count > before:
                # the bound grows first, so the new workers' first pushes are not dropped as stale
                ray.get(self.server.set_workers.remote(len(self.pool.slots) + len(reserved), self.pool.removed),
                        timeout=STATUS_TIMEOUT_S)
                added = self.pool.grow(reserved)
        except Exception:
            if not added:
                self.pool.release(reserved)
            raise
        bound = staleness_bound(self.config.max_staleness, count)
        warning = staleness_warning(self.config.max_staleness, count, mode_of(self.config))
        self.events.append(f"resize: {before} -> {count} workers" + (f", added {added}" if added else "")
                           + (f", removing {removed} after their push in flight" if removed else "")
                           + f"; staleness bound {bound}" + (f"  {warning}" if warning else ""))
        return {"workers": count, "added": added, "removed": removed, "staleness_bound": bound}

    # --- watch ---
    def poll(self) -> Status:
        """Refresh the status, report worker losses and recoveries and the server's restarts,
        start an evaluation when one is due. Raises a worker's own error, and CrashLoop."""
        import ray

        status = ray.get(self.server.status.remote(), timeout=STATUS_TIMEOUT_S)
        self._report_health(status)
        self.events.extend(self.server_health.update(status))
        self.run.set(status=status, status_time=time.time())
        if status.writer_error and self.run.request_stop(f"the run's log cannot be written ({status.writer_error})"):
            # a full disk: end cleanly now (the records wait in the server's memory) rather than train unlogged
            self.events.append(f"stopping: the run's log cannot be written: {status.writer_error}")
        if status.storage_lost and self.run.request_stop(f"the run lost its --storage ({status.storage_lost})"):
            # another launch owns the copy now: training on would only pile up refused uploads
            self.events.append(f"stopping: the run lost its --storage: {status.storage_lost}")
        superseded = status.counters.get("checkpoints_superseded", 0)
        if superseded > self._superseded:  # saves slower than the cadence: only the newest waits (memory bounded)
            self.events.append(f"checkpoint: {superseded - self._superseded} due checkpoint(s) replaced by a newer "
                               f"one before they were saved (a save takes longer than --checkpoint-every "
                               f"{self.config.checkpoint_every} updates; raise it)")
            self._superseded = superseded
        if status.perturbation_index != self._perturbation_seen:
            if status.perturbation_index >= 0:
                self.events.append(f"perturbation from episode {status.perturbation_since}: {status.perturbation}")
            self._perturbation_seen = status.perturbation_index
        for i, what in self.pool.retire_finished():
            self.server.set_workers.remote(len(self.pool.slots), self.pool.removed)
            self.events.append(f"worker {i} removed: {what}")
        target = len(self.pool.slots)  # the ones being removed still push
        if (status.workers_target, status.server_incarnation) != (target, self._told):  # a restarted server
            self.server.set_workers.remote(target, self.pool.removed)
            self._told = status.server_incarnation
        runs = self.pool.runs(active_only=True)
        done, _ = ray.wait(runs, num_returns=len(runs), timeout=0)
        for ref in done:
            ray.get(ref)  # re-raises a worker's own exception
        self.evaluations.poll(status.episodes, training=status.state == "running")
        return status

    def finished(self) -> bool:
        return self.run.status.state == "done"

    def _report_health(self, status: Status) -> None:
        import ray

        alive = {n["NodeID"] for n in ray.nodes() if n["Alive"]}
        self.events.extend(self.health.update(status.workers, alive))

    # --- control (also used by the gRPC service) ---
    def snapshot(self) -> Status:
        return self.run.snapshot()

    def curves(self, max_points: int) -> dict:
        import ray

        if self.server is None:
            return {"tests": [], "losses": []}
        return ray.get(self.server.curves.remote(max_points), timeout=STATUS_TIMEOUT_S)

    def request_checkpoint(self) -> dict:
        import ray

        if self.server is None:
            raise RuntimeError("the run has not started yet")
        return ray.get(self.server.save_checkpoint.remote(), timeout=CHECKPOINT_TIMEOUT_S)

    def request_stop(self, reason: str) -> None:
        self.run.request_stop(reason)

    # --- stop ---
    def stop(self, evaluate: bool) -> dict:
        """Stop the workers, write the final checkpoint, then (optionally) the final tests,
        bounded in time: a failed or hung evaluation loses nothing."""
        import ray

        ray.get(self.server.request_stop.remote(), timeout=STATUS_TIMEOUT_S)
        runs = self.pool.runs()
        ray.wait(runs, num_returns=len(runs), timeout=STOP_TIMEOUT_S)
        ckpt = ray.get(self.server.save_checkpoint.remote(), timeout=CHECKPOINT_TIMEOUT_S)
        try:
            tests = self.evaluations.final(evaluate, wait_s=STOP_TIMEOUT_S)
            if tests:
                self.run.set(final_test=tests["large"], final_periodic_test=tests["periodic"])
        except (ray.exceptions.RayError, TimeoutError) as e:
            self.events.append(f"final evaluation failed ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                               f"); the checkpoint at version {ckpt['version']} is written")
        self.poll_quietly()
        return ckpt

    def emergency_checkpoint(self) -> dict | None:
        """After a failure: the server's checkpoint if it still answers, else None."""
        import ray

        if self.server is None:
            return None
        try:
            return ray.get(self.server.save_checkpoint.remote(), timeout=CHECKPOINT_TIMEOUT_S)
        except Exception:  # noqa: BLE001 - the run is failing already; say what is left
            return None

    def poll_quietly(self) -> None:
        """The last status of a run that is ending, with the worker events no poll saw yet
        (a worker that re-registered after the last poll)."""
        import ray

        try:
            status = ray.get(self.server.status.remote(), timeout=10)
            self._report_health(status)  # first: it marks the worker states the published status shows
            self.run.set(status=status, status_time=time.time())
        except Exception:  # noqa: BLE001 - the run is ending (a crash loop included); the last status stands
            pass

    def shutdown(self, close_timeout: float = 120.0) -> str:
        """Remove the run's actors; the server closes last (its logs flushed, the last copy to
        --storage made, within close_timeout). Returns why that copy failed ("" if it did not,
        or there is no --storage)."""
        import ray

        if self.evaluations is not None:
            self.evaluations.shutdown()
        if self.pool is not None:
            self.pool.shutdown()
        error = ""
        if self.server is not None:
            try:
                error = ray.get(self.server.close.remote(), timeout=close_timeout) or ""
            except Exception as e:  # noqa: BLE001 - the run is over either way; say what was not finished
                error = f"the parameter server did not close within {close_timeout:.0f} s ({type(e).__name__})"
            ray.kill(self.server, no_restart=True)
            self.server = None
        return error

"""The parameter server (SPEC §8): one Ray actor that numbers the weights' versions.

It takes each push as it arrives (never waiting for all workers), decides whether to apply
it (policy.py: staleness, magnitude; the incarnation; the episode budget), has its applier
apply it (appliers.py: Adam here, in K shards, or a central learner), counts, and replies
with the newest version; workers fetch the weights by version (wire.py). Everything that
does not change the weights (the logs, TensorBoard, the Ray metrics, the checkpoints) is the
recorder's, on a writer thread in push order (recorder.py).

Concurrency: pushes run one at a time in the "grad" group; status, weights and control
calls in the "control" group, so they never queue behind the pushes. One lock guards the
weights and counters while they change or are copied.

Restart: Ray restarts the actor after a crash; it then reloads the run's own checkpoint
(its version never goes back past it) under a new incarnation, so a version number issued
again is never mistaken for a lost one. A checkpoint it cannot read fails loudly rather than
be taken for another run's and the run started over.
"""

from __future__ import annotations

import collections
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import ray

from aec_dist.config import Config
from aec_dist.interfaces import (
    DropReason,
    Push,
    PushRecord,
    PushReply,
    Status,
    TestRecord,
    WeightsTag,
)
from aec_dist.learner import checkpoint
from aec_dist.learner.networks import init_weights, make_network
from aec_dist.learner.optimiser import Adam, lr_factor_at
from aec_dist.param_server import appliers
from aec_dist.param_server.actor import restarted_by_ray
from aec_dist.param_server.appliers import Settle
from aec_dist.param_server.durability import Durability, Snapshot, restore_source
from aec_dist.param_server.mirrors import Mirrors
from aec_dist.param_server.modes import mode_of
from aec_dist.param_server.policy import StalenessBound
from aec_dist.param_server.recorder import Recorder, merged_curve
from aec_dist.param_server.status import RateWindow, assemble_status, budget_reached
from aec_dist.param_server.workers import WorkerTable
from aec_dist.sim.perturb import Schedule


class ParameterServer:
    def __init__(self, config: Config, run_id: str, resume: str = "", background_writes: bool = True,
                 publish_interval_s: float | None = None):
        import torch

        self.mode = mode_of(config)
        torch.set_num_threads(self.mode.server_threads(config))
        self.config, self.run_id = config, run_id
        self.run_dir = Path(config.run_dir)
        self.ckpt_path = self.run_dir / checkpoint.FILE_NAME
        self.incarnation = uuid.uuid4().hex[:8]
        self.started = time.time()
        self._lock = threading.RLock()
        net = make_network(config.network)
        self.layout, self.n_params = net.layout, net.n_params
        adam = Adam(net.sizes, net.n_ae_params, config.ae_lr, config.critic_lr)
        self.counters = {"episodes": 0, "updates_applied": 0, **{f"dropped_{r}": 0 for r in DropReason},
                         "restarts": 0, "resumed_at": 0}
        restarted = restarted_by_ray()
        source, ckpt = restore_source(self.ckpt_path, run_id, resume, self.layout)
        self.restored_from, averaged = str(source or ""), None
        self.restored_version = ckpt.version if ckpt is not None else 0
        if ckpt is not None:
            flat, self.version, averaged = ckpt.weights, ckpt.version, ckpt.averaged
            adam.load_state_dict(ckpt.adam)
            self.counters.update(ckpt.counters)
            if ckpt.run_id != run_id:  # a continuation (not a restart): its workers' streams start anew here
                self.counters["resumed_at"] = self.counters["episodes"]
        else:
            flat, self.version = init_weights(config.seed, config.network)[1].flat, 0
        if restarted:  # counted with or without a checkpoint to restart from
            self.counters["restarts"] += 1
        self.mirrors = Mirrors(config.buffer_size, patches=self.mode.mirror_patches)
        for worker, state in (ckpt.replay.items() if ckpt is not None else ()):
            if worker < config.workers:  # (a continuation with fewer workers leaves the others' behind)
                self.mirrors.restore(worker, state)
        self.applier = appliers.create(config, net, flat, adam, averaged, self.version, self.mirrors)
        self.node = ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
        self.stop_requested = False
        self.staleness_hist: collections.Counter[int] = collections.Counter()
        self.workers = WorkerTable()
        self.bound = StalenessBound(config.max_staleness, config.workers)  # follows the launcher's count
        self.schedule = Schedule(config.perturb)
        self.recent: collections.deque[dict] = collections.deque(maxlen=20)
        self.rates = RateWindow()
        self.durability = Durability(config, run_id, self.layout, self.applier.state, restored=source is not None,
                                     version=self.version, restarted=restarted,
                                     continued=ckpt.run_id if ckpt is not None and ckpt.run_id != run_id else "")
        self.recorder = Recorder(self.run_dir, run_id, self.counters["episodes"], restored=source is not None,
                                 tensorboard=config.tensorboard, save=self.durability.save, background=background_writes)
        in_place = source is not None and Path(source).resolve() == self.ckpt_path.resolve()
        self.log_gap = max(0, self.counters["episodes"] - self.recorder.logged_to) if in_place else 0
        """Episodes the checkpoint holds that its log lost (the log can only be behind it); a
        continuation into a new run directory starts a new log, with no gap to speak of."""
        self._published: tuple[int, list] | None = None
        self.publish_interval_s = publish_interval_s
        self._published_at, self._put_s = 0.0, 0.0
        self._marked = set(self.recorder.history["perturbations"])  # steps whose change the log already marks
        self._mark_change(self.counters["episodes"])  # a change at the count this run starts from

    # --- the training path ---
    @ray.method(concurrency_group="grad")
    def push(self, push: Push) -> PushReply:
        """Take one push (one at a time: only this method changes the weights): admit it,
        compute (learner mode: outside the lock), check, apply, record, reply."""
        now = time.time()
        summary = dict(push.summary)
        if push.sent_at:
            summary["perf/queue_s"] = max(0.0, now - push.sent_at)  # waiting behind other pushes
        with self._lock:
            self.workers.heartbeat(push.worker, now)
            if push.base is None:  # played on weights it never got (a worker's fetches all met a dead shard)
                staleness, reason, admitted = 0, DropReason.MALFORMED, None
            else:
                staleness = self.version - push.base.version if self.mode.can_be_stale else 0
                reason, admitted = self._admit(push, staleness, summary)
        gradient = None
        if reason is None:
            gradient, losses = self.applier.compute(push, admitted)
            summary.update(losses)
        with self._lock:
            reason = reason or self.applier.check(push, gradient)
            if reason is None:
                self.version += 1
                self.applier.apply(push, gradient, self.version)
                summary["grads/lr_factor"] = lr_factor_at(self.config, self.version)  # the rate this update had
                self._count_applied(push, staleness, summary, now)
            else:
                self.counters[f"dropped_{reason}"] += 1
            record = self._record(push, reason, staleness, summary, now)
            self.recorder.emit(record)  # under the lock: a snapshot of version v follows v's record
        self.applier.settle(Settle.ALL if self.config.max_staleness == 0 else Settle.BACKLOG)
        if reason is None:
            self._mark_change(record.step)
        return self._reply(push, reason, record)

    def _admit(self, push: Push, staleness: int, summary: dict) -> tuple[DropReason | None, Any]:
        if self.stop_requested or self._budget_reached():
            return DropReason.BUDGET, None
        if push.base.incarnation != self.incarnation:
            return DropReason.RESTART, None
        if not self.mode.can_be_stale:  # (learner mode) how far behind the weights it played on were
            summary["perf/acting_lag"] = self.version - push.base.version  # versions behind, while playing
        return self.applier.admit(push, staleness, self.bound(push.base.version))

    def _count_applied(self, push: Push, staleness: int, summary: dict, now: float) -> None:
        self.counters["updates_applied"] += 1
        self.counters["episodes"] += 1
        self.staleness_hist[staleness] += 1
        self.workers.applied(push.worker, staleness)
        if push.worker in self.workers.removed:  # its last batch is gathered: its mirror can go
            self.mirrors.drop(push.worker)
        elif self.mode.mirror_on_apply:  # (learner mode mirrored it when admitting it)
            self.mirrors.add(push.worker, push.magno, push.actions, push.rewards)
        self.recent.append(summary)
        self.rates.add(now, self.counters["episodes"], self.counters["updates_applied"])

    def _record(self, push: Push, reason: DropReason | None, staleness: int, summary: dict, now: float
                ) -> PushRecord:
        """This push's log record (and, every checkpoint_every updates, the state to save after it)."""
        rates, episodes = self.rates.rates(now), self.counters["episodes"]
        applied = reason is None
        values = {**summary, "perf/staleness": staleness, "perf/episodes_per_s": rates["episodes_per_s"],
                  "perf/updates_per_s": rates["updates_per_s"], "worker": push.worker, "version": self.version,
                  "applied": applied, "reason": str(reason or "applied"), "incarnation": self.incarnation}
        save = applied and self.version % self.config.checkpoint_every == 0
        return PushRecord(step=episodes, values=values, worker=push.worker, reason=str(reason or "applied"),
                          staleness=staleness, version=self.version, summary=summary, rates=rates,
                          workers=self.bound.workers, bound=self.bound(), perturbation=self.schedule.index_at(episodes),
                          checkpoint=self._snapshot() if save else None)

    def _reply(self, push: Push, reason: DropReason | None, record: PushRecord) -> PushReply:
        if self.config.max_staleness == 0:  # the synchronous worker adopts the reply's weights
            tag, ref = self.latest()
        else:  # the others ask for the newest at the top of their loop: no ray.put here
            tag, ref = WeightsTag(self.incarnation, record.version), []
        done = self.stop_requested or push.worker in self.workers.removed or self._budget_reached()
        if done:
            with self._lock:
                self.workers.stopped(push.worker)
        return PushReply(applied=reason is None, reason=reason or "applied", latest=tag, weights_ref=ref,
                         stop=done, perturbation=record.perturbation)

    def _budget_reached(self) -> bool:
        return budget_reached(self.config, self.counters["episodes"])

    def _mark_change(self, episodes: int) -> None:
        """Log a --perturb change that takes effect at this episode count, once (the report
        and the recovery table read these records)."""
        k = self.schedule.index_at(episodes)
        if k >= 0 and self.schedule.index_at(episodes - 1) != k and episodes not in self._marked:
            self._marked.add(episodes)
            self.recorder.emit(TestRecord(step=episodes, values={"perturbation/index": k,
                                                                 "perturbation/text": self.schedule.state(k).text()}))

    # --- weights and control ---
    @ray.method(concurrency_group="control")
    def latest(self) -> tuple[WeightsTag, list]:
        """The newest weights: one publish per version, shared by everyone who asks. When
        versions come faster than a put takes (~2 ms; many workers), a version is published
        only once the previous publish is older than `publish_interval_s` (default: as long
        as the last put took), so publishing takes at most about half of the server's time;
        the tag is the published version, so staleness is still counted exactly. The
        synchronous mode (max_staleness 0) publishes every version."""
        with self._lock:
            now = time.perf_counter()
            interval = self._put_s if self.publish_interval_s is None else self.publish_interval_s
            due = self.config.max_staleness == 0 or now - self._published_at >= interval
            if self._published is None or (self._published[0] != self.version and due):
                self._published = (self.version, self.applier.publish(self.version))
                self._published_at, self._put_s = now, time.perf_counter() - now
            return WeightsTag(self.incarnation, self._published[0]), self._published[1]

    @ray.method(concurrency_group="control")
    def averaged_weights(self) -> tuple[WeightsTag, list]:
        """The tested policy's averaged weights (--ema-decay) now, as latest() the raw ones."""
        if not self.config.ema_decay:
            raise ValueError("this run keeps no averaged weights (--ema-decay 0)")
        with self._lock:
            return WeightsTag(self.incarnation, self.version), self.applier.averaged(self.version)

    @ray.method(concurrency_group="control")
    def register(self, worker: int, node: str, pid: int, restarts: int = 0) -> dict[str, Any]:
        """A worker (re)starting: how often it restarted, its mirrored replay buffer, and the
        --perturb change in force."""
        with self._lock:
            count = self.workers.register(worker, node, pid, restarts, self.mirrors.size(worker))
            return {"restarts": count, "mirror": self.mirrors.state(worker),
                    "perturbation": self.schedule.index_at(self.counters["episodes"]),
                    "resumed_at": self.counters["resumed_at"]}

    @ray.method(concurrency_group="control")
    def restore_mirror(self, worker: int, state: dict[str, np.ndarray]) -> None:
        """A worker re-uploading its buffer after this server restarted (ReplayBuffer.state(): the
        checkpoint's copy is older than the worker's own)."""
        with self._lock:
            self.mirrors.restore(worker, state)

    @ray.method(concurrency_group="control")
    def set_workers(self, count: int, removed: list[int]) -> None:
        """The launcher's worker count (the default staleness bound follows it) and the
        workers it removed: each one's next reply says stop, after its push is handled."""
        with self._lock:
            self.bound.set_workers(self.version, count)
            self.workers.remove(removed)
            for i in removed:
                self.mirrors.drop(i)  # 24.6 MB each, never read again

    @ray.method(concurrency_group="control")
    def report_test(self, result: dict) -> None:
        """An evaluator's test (SPEC §9), at the episode and version it measured."""
        self.recorder.test(result)

    @ray.method(concurrency_group="control")
    def save_checkpoint(self) -> dict:
        """A checkpoint now, once the log holds every record so far (else: the error, and the last one stands)."""
        with self._lock:
            snapshot = self._snapshot()
        if not self.recorder.drain():
            return self.durability.refused(snapshot.version, f"the log is behind ({self.recorder.error})")
        self.recorder.sync()
        return self.durability.save(snapshot)

    def _snapshot(self) -> Snapshot:
        """Under the lock: this version's state (copies, or the shards' pending states), counters
        and replay buffers (~25 MB a worker at the defaults: docs/operations.md)."""
        return Snapshot(self.version, dict(self.counters), self.applier.snapshot(self.version), self.mirrors.states())

    @ray.method(concurrency_group="control")
    def request_stop(self) -> None:
        self.stop_requested = True

    @ray.method(concurrency_group="control")
    def status(self) -> Status:
        self.applier.settle(Settle.READY)  # the shards' versions as of now
        now = time.time()
        with self._lock:  # a consistent copy; the pushes change these
            copied = (dict(sorted(self.staleness_hist.items())), list(self.recent), dict(self.counters), self.version,
                      self.workers.view(now), self.rates.rates(now), self.bound())
        return assemble_status(self, now, *copied)

    @ray.method(concurrency_group="control")
    def curves(self, max_points: int = 500) -> dict[str, list]:
        """Test errors (every evaluation) and training numbers (means over blocks of
        episodes, merged further to at most max_points)."""
        history = self.recorder.snapshot()  # (the tests capped as the losses are: the newest max_points)
        return {"tests": history["tests"][-max_points:], "losses": merged_curve(history["losses"], max_points)}

    @ray.method(concurrency_group="control")
    def close(self) -> str:
        """Flush and close the logs, then the last copy to --storage; returns why that copy
        failed ("" if it did not)."""
        self.recorder.close()
        return self.durability.close()

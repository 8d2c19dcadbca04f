"""The parameter server (SPEC §8): one Ray actor holding the weights and the Adam state.

It applies each gradient as it arrives (never waiting for all workers), bumps the
version, and publishes the newest weights once per version as one object-store
reference that every worker shares. Each gradient's staleness (server version minus
the version it was computed on) is recorded; gradients staler than `max_staleness`,
non-finite ones, and ones from before a server restart are dropped and counted.

Concurrency: pushes run one at a time in the "grad" group; status, weights and
control calls run in the "control" group, so they never queue behind the pushes
waiting. One lock guards the weights and counters while they change or are copied (a
status or weights call waits at most for the one Adam step in progress, ~5 ms).
What does not change the weights (the JSONL record, TensorBoard, the Ray metrics and
the periodic checkpoint) is done by one writer thread, off the gradient path, in push
order (`background_writes=False` keeps it inline, for benchmarks.scale's comparison).

Workers: the launcher tells the server how many workers the run has (the default
staleness bound follows it) and which ones were removed (their next reply says stop).

Restart: Ray restarts the actor after a crash; it then reloads the run's latest
checkpoint (its version never goes back past it) under a new incarnation.
"""

from __future__ import annotations

import collections
import os
import queue
import sys
import threading
import time
import uuid
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import ray

from aec_dist.config import Config, staleness_bound
from aec_dist.interfaces import Push, PushReply, Status, WeightsTag
from aec_dist.learner import checkpoint
from aec_dist.learner.evaluation import test_record
from aec_dist.learner.networks import AECNet, Weights, init_weights
from aec_dist.learner.replay import ReplayBuffer
from aec_dist.learner.update import Adam, Polyak, compute_gradients, lr_factor, resolve_precision
from aec_dist.logs import JsonlLogger, TensorBoardLogger, WindowMeanLogger, read_jsonl, truncate_jsonl
from aec_dist.param_server.metrics import RunMetrics
from aec_dist.param_server.shard import create_shards, gather_state, shard_spans
from aec_dist.sim.perturb import Schedule
from aec_dist.storage import RunStorage, Syncer

HEARTBEAT_LOST_S = 60.0
"""A worker silent for this long is reported lost."""
LOSS_BLOCK = 50
"""Training numbers enter the history as means over blocks of this many episodes."""
CURVE_PREFIXES = ("losses/", "rewards/", "errors/train_")
DROP_REASONS = ("stale", "nonfinite", "too_large", "restart", "budget", "malformed")
SHARD_INFLIGHT = 8
"""With --shards: applied pushes whose shard applies may still be running; beyond it the
server waits for the oldest (backpressure: the shards never fall far behind)."""


class ParameterServer:
    def __init__(self, config: Config, run_id: str, resume: str = "", background_writes: bool = True,
                 publish_interval_s: float | None = None):
        import torch

        # the learner computes updates with the workers' thread count; applying Adam needs one
        torch.set_num_threads(config.torch_threads if config.mode == "learner" else 1)
        self.config, self.run_id = config, run_id
        self.run_dir = Path(config.run_dir)
        self.ckpt_path = self.run_dir / checkpoint.FILE_NAME
        self.incarnation = uuid.uuid4().hex[:8]
        self.started = time.time()
        self._lock = threading.RLock()
        # learner mode's device: the launcher resolves "auto" (and reserves the GPU); a server
        # made without one computes on the CPU. Weights and Adam stay on the CPU (Adam is
        # ~1 ms here): the device computes the gradient only.
        device = config.learner_device if config.mode == "learner" and config.learner_device != "auto" else "cpu"
        if device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("learner_device cuda: torch in the parameter server sees no CUDA device "
                               f"(torch {torch.__version__}: a CPU-only build?)")
        self.device = torch.device(device)
        self.net = net = AECNet().to(self.device)  # the learner's (learner mode); its layout for checkpoints
        self.layout = net.layout
        self.adam = Adam(net.sizes, net.n_ae_params, config.ae_lr, config.critic_lr)
        self.counters = {"episodes": 0, "updates_applied": 0, **{f"dropped_{r}": 0 for r in DROP_REASONS},
                         "restarts": 0}
        self.restored_from = ""
        source = self._checkpoint_to_restore(resume)
        averaged = None
        if source is not None:
            ckpt = checkpoint.load(source, expected_layout=self.layout)
            self.flat, self.version, averaged = ckpt.weights, ckpt.version, ckpt.averaged
            self.adam.load_state_dict(ckpt.adam)
            self.counters.update(ckpt.counters)
            self.restored_from = str(source)
        else:
            _, weights = init_weights(config.seed)
            self.flat, self.version = weights.flat, 0
        # --shards K: the weights and Adam state live in K shard actors from here on (self.flat
        # and self.adam keep the start state only); see shard.py
        self.shard_spans = shard_spans(config.shards, net) if config.shards > 1 else []
        self.shards = (create_shards(self.shard_spans, net, self.flat, self.adam.state_dict(), config, self.version,
                                     averaged) if self.shard_spans else [])
        # --ema-decay: the tested policy's averaged weights (in the shards, with --shards)
        self.average = (Polyak(self.flat if averaged is None else averaged, config.ema_decay, updates=self.version)
                        if config.ema_decay and not self.shards else None)
        self.shard_versions = [self.version] * len(self.shards)  # each shard's last confirmed apply
        self.shard_pids = ray.get([shard.pid.remote() for shard in self.shards]) if self.shards else []
        self._applies: collections.deque[list] = collections.deque()
        self._applies_lock = threading.Lock()  # the push thread and status() collect them
        if _restarted_by_ray():  # counted with or without a checkpoint to restart from
            self.counters["restarts"] += 1
        self.node = ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
        self.stop_requested = False
        self.staleness_hist: collections.Counter[int] = collections.Counter()
        self.workers: dict[int, dict[str, Any]] = {}
        self.n_workers = config.workers  # the launcher's count (set_workers), for the staleness bound
        self.schedule = Schedule(config.perturb)
        self._counts = [(0, config.workers)]  # (from version, worker count): see bound()
        self.removed: set[int] = set()
        self.mirrors: dict[int, ReplayBuffer] = {}
        self.recent: collections.deque[dict[str, float]] = collections.deque(maxlen=20)
        self.rate_window: collections.deque[tuple[float, int, int]] = collections.deque(maxlen=600)
        self.last_checkpoint = {"path": str(self.ckpt_path) if source else "", "version": self.version,
                                "time": time.time() if source else 0.0}
        self._save_lock = threading.Lock()  # one save at a time: a checkpoint never goes back a version
        log_path = self.run_dir / "metrics.jsonl"
        # Going back to a checkpoint rolls back the steps logged after it (a crash of this
        # server, or of the launcher before --resume): no step is ever in the log twice.
        self.rolled_back = truncate_jsonl(log_path, self.counters["episodes"])
        self.history = self._history_from_log()
        self._block: list[dict[str, float]] = []
        self.log = JsonlLogger(log_path)  # every record: the source of truth
        # every test's runs (joint x start x stimulus errors): apart, to keep the log's records small
        truncate_jsonl(self.run_dir / "tests.jsonl", self.counters["episodes"])
        self.test_runs = JsonlLogger(self.run_dir / "tests.jsonl")
        self.tensorboard = (WindowMeanLogger(TensorBoardLogger(
            self.run_dir / "tensorboard", purge_step=self.counters["episodes"] + 1 if source else None))
            if config.tensorboard else None)
        self.metrics = RunMetrics(run_id)
        self._published: tuple[int, list] | None = None
        self.publish_interval_s = publish_interval_s
        self._published_at, self._put_s = 0.0, 0.0
        self.storage = RunStorage(config.storage) if config.storage else None
        self.syncer = Syncer(self.storage, self.run_dir, config.storage_sync_s) if self.storage else None
        self._outbox: queue.Queue | None = None
        if background_writes:
            self._outbox = queue.Queue()
            self._writer = threading.Thread(target=self._write_loop, name="aec-server-writer", daemon=True)
            self._writer.start()
        self._marked = set(self.history["perturbations"])  # steps whose change the log already marks
        # a change at the very count this run starts from (--resume CKPT --perturb "E:...")
        self._mark_change(self.counters["episodes"])

    def _checkpoint_to_restore(self, resume: str) -> Path | None:
        """After a crash of this run: its own latest checkpoint; else the --resume one."""
        if self.ckpt_path.is_file():
            try:
                own = checkpoint.load(self.ckpt_path, expected_layout=self.layout)
            except checkpoint.CheckpointError:
                own = None
            if own is not None and own.run_id == self.run_id:
                return self.ckpt_path
        return checkpoint.resolve(resume) if resume else None

    def _history_from_log(self) -> dict[str, list]:
        """The curves so far, from the run's own log (after a restart)."""
        history: dict[str, list] = {"tests": [], "large_tests": [], "losses": [], "perturbations": []}
        path = self.run_dir / "metrics.jsonl"
        if path.is_file():
            block: list[dict] = []
            for r in read_jsonl(path):
                if "errors/test_pan" in r:
                    history["tests"].append(r)
                elif "errors/large_test_pan" in r:
                    history["large_tests"].append(r)
                elif "perturbation/index" in r:
                    history["perturbations"].append(r["step"])
                elif r.get("applied"):
                    block.append(r)
                    if len(block) == LOSS_BLOCK:
                        history["losses"].append(_block_mean(block))
                        block = []
        return history

    # --- the training path ---
    @ray.method(concurrency_group="grad")
    def push(self, push: Push) -> PushReply:
        """Apply one push (pushes come one at a time: only this method changes the weights).
        Gradients mode: the worker's gradient. Learner mode: the episode goes into this
        worker's buffer, then one update on the batch the worker drew, computed here on
        the newest weights (outside the lock: status and weight calls go on meanwhile)."""
        now = time.time()
        learner = self.config.mode == "learner"
        summary = dict(push.summary)
        if push.sent_at:
            summary["perf/queue_s"] = max(0.0, now - push.sent_at)  # waiting behind other pushes
        with self._lock:
            worker = self.workers.setdefault(push.worker, {"episodes": 0, "restarts": 0, "node": "", "pid": 0})
            worker["last_heartbeat"] = now
            base = push.base
            reason = "applied"
            # learner mode: the update is computed on the newest weights, so never stale
            staleness = 0 if learner else self.version - base.version
            gradient = batch = None
            if self.stop_requested or (self.config.episodes and self.counters["episodes"] >= self.config.episodes):
                reason = "budget"
            elif base.incarnation != self.incarnation:
                reason = "restart"
            elif learner:
                summary["perf/acting_lag"] = self.version - base.version  # versions behind, while playing
                self._mirror(push)  # as the worker's own buffer: with this episode, before the draw
                if (batch := self._gather(push)) is None:
                    reason = "malformed"
            elif staleness > self.bound(base.version):
                reason = "stale"
            elif self.shards:
                if not (isinstance(push.gradient_refs, list) and len(push.gradient_refs) == len(self.shards)
                        and all(isinstance(r, ray.ObjectRef) for r in push.gradient_refs)
                        and isinstance(push.gradient_max, float)):
                    reason = "malformed"
            elif (gradient := decode_gradient(push.gradient, self.config.wire, self.flat.shape)) is None:
                reason = "malformed"
        if batch is not None:
            start = time.perf_counter()
            self.net.set_flat(self.flat)
            gradient, losses = compute_gradients(self.net, batch, self.config.precision,
                                                 huber_delta=self.config.huber_delta,
                                                 critic_clip=self.config.critic_clip)
            summary.update(losses)
            summary["perf/learner_update_s"] = time.perf_counter() - start
        with self._lock:
            if reason == "applied":
                largest = push.gradient_max if self.shards else float(np.abs(gradient).max())
                if not np.isfinite(largest):
                    reason = "nonfinite"
                elif largest > self.config.max_gradient:
                    reason = "too_large"  # finite, but its square would overflow Adam's state (or nearly)
            if reason == "applied":
                if self.shards:  # each shard fetches and applies its slice, in this order
                    self._applies.append([shard.apply.remote(self.version + 1, [ref])
                                          for shard, ref in zip(self.shards, push.gradient_refs)])
                else:
                    cfg = self.config
                    self.adam.step(self.flat, gradient, lr_factor(cfg.lr_schedule, cfg.lr_final, self.version + 1,
                                                                  cfg.episodes))
                    if self.average is not None:
                        self.average.update(self.flat)
                self.version += 1
                self.counters["updates_applied"] += 1
                self.counters["episodes"] += 1
                self.staleness_hist[staleness] += 1
                worker["episodes"] += 1
                worker["last_staleness"] = staleness
                if not learner and push.worker not in self.removed:  # a removed worker's buffer is never read
                    self._mirror(push)
                if push.worker in self.removed:  # its last batch is gathered: its mirror can go (learner mode)
                    self.mirrors.pop(push.worker, None)
                self.recent.append(summary)
                self._block.append({"step": self.counters["episodes"], **summary})
                if len(self._block) == LOSS_BLOCK:
                    self.history["losses"].append(_block_mean(self._block))
                    self._block = []
                self.rate_window.append((now, self.counters["episodes"], self.counters["updates_applied"]))
            else:
                self.counters[f"dropped_{reason}"] += 1
            rates = self._throughput(now)
            version, episodes, n_workers, bound = self.version, self.counters["episodes"], self.n_workers, self.bound()
            removed = push.worker in self.removed
            perturbation = self.schedule.index_at(episodes)
        if self.shards:
            self._settle_applies("all" if self.config.max_staleness == 0 else "backlog")
        if reason == "applied":
            self._mark_change(episodes)
        record = {**summary, "perf/staleness": staleness, "perf/episodes_per_s": rates["episodes_per_s"],
                  "perf/updates_per_s": rates["updates_per_s"], "worker": push.worker, "version": version,
                  "applied": reason == "applied", "reason": reason, "incarnation": self.incarnation}
        save = reason == "applied" and version % self.config.checkpoint_every == 0
        self._emit(("push", record, episodes, (push.worker, reason, staleness, version, summary, rates,
                                                         n_workers, bound, perturbation), save))
        if self.config.max_staleness == 0:  # the synchronous worker adopts the reply's weights
            tag, ref = self.latest()
        else:  # the others ask for the newest at the top of their loop: no ray.put here
            tag, ref = WeightsTag(self.incarnation, version), []
        done = (self.stop_requested or removed
                or bool(self.config.episodes and self.counters["episodes"] >= self.config.episodes))
        return PushReply(applied=reason == "applied", reason=reason, latest=tag, weights_ref=ref, stop=done,
                         perturbation=perturbation)

    def _settle_applies(self, wait: str) -> None:
        """Collect the shards' finished applies, oldest first, waiting for "all" (the
        synchronous mode: its worker then fetches exactly this version), for the
        "backlog" beyond SHARD_INFLIGHT pushes, or only taking those "ready". An apply that
        failed (a shard died, or a slice was lost with its worker before the shard fetched
        it) would leave the shards at different versions: this process ends instead, and
        Ray restarts the server from its checkpoint with new shards (as after a killed
        server). Status calls only take what is "ready", and not while the push thread waits."""
        if not self._applies_lock.acquire(blocking=wait != "ready"):
            return
        try:
            while self._applies:
                refs = self._applies[0]
                if not (wait == "all" or (wait == "backlog" and len(self._applies) > SHARD_INFLIGHT)):
                    ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
                    if len(ready) < len(refs):
                        return
                try:
                    versions = ray.get(refs)
                except ray.exceptions.RayError as e:
                    print(f"parameter server: a shard's apply failed ({type(e).__name__}: "
                          f"{str(e).splitlines()[0]}); restarting from the last checkpoint with new shards",
                          file=sys.stderr, flush=True)
                    os._exit(1)
                self._applies.popleft()
                self.shard_versions = versions
        finally:
            self._applies_lock.release()

    def _mark_change(self, episodes: int) -> None:
        """Log a --perturb change that takes effect at this episode count, once (the report
        and the recovery table read these records)."""
        k = self.schedule.index_at(episodes)
        if k >= 0 and self.schedule.index_at(episodes - 1) != k and episodes not in self._marked:
            self._marked.add(episodes)
            self._emit(("test", {"perturbation/index": k, "perturbation/text": self.schedule.state(k).text()},
                        episodes, None, False))

    def _perturbation_status(self, episodes: int) -> dict[str, Any]:
        k = self.schedule.index_at(episodes)
        return {"index": k, "text": self.schedule.state(k).text(),
                "since": self.schedule.changes[k][0] if k >= 0 else 0}

    def bound(self, base_version: int | None = None) -> int:
        """The staleness bound in force (it follows the worker count with the default -1);
        for a gradient computed on `base_version`, the one of the most workers the run had
        since then (a gradient whose cycle began with 10 workers is as stale as theirs, even
        if the run has shrunk to 1 since)."""
        n = self.n_workers
        if base_version is not None:
            before = [c for v, c in self._counts if v <= base_version]
            n = max([c for v, c in self._counts if v > base_version] + before[-1:] + [n])
        return staleness_bound(self.config.max_staleness, n)

    # --- the writer (off the gradient path) ---
    def _emit(self, item: tuple) -> None:
        if self._outbox is None:
            self._write(item)
        else:
            self._outbox.put(item)

    def _write(self, item: tuple) -> None:
        kind, record, step, metrics_args, save = item
        self.log.write(record, step)
        if kind == "push":
            if self.tensorboard is not None:
                self.tensorboard.write(record, step)
            self.metrics.on_push(*metrics_args)
        else:  # an evaluation, or a perturbation change (metrics_args None)
            if self.tensorboard is not None:
                self.tensorboard.write_through({k: v for k, v in record.items() if not isinstance(v, str)}, step)
            if metrics_args is not None:
                if metrics_args["stats"] is not None:  # a periodic test: the curve's gauges
                    self.metrics.on_test(metrics_args["stats"])
                self.test_runs.write(metrics_args["runs"], step)
        if save:
            self._save()

    def _write_loop(self) -> None:
        while (item := self._outbox.get()) is not None:
            if isinstance(item, threading.Event):  # a _drain() marker: everything before it is written
                item.set()
                continue
            try:
                self._write(item)
            except Exception as e:  # noqa: BLE001 - a failed write must not stop the ones after it
                print(f"parameter server: writing a record failed: {type(e).__name__}: {e}", file=sys.stderr,
                      flush=True)

    def _drain(self, timeout: float = 60.0) -> None:
        """Wait until every record queued so far is written (not those queued meanwhile)."""
        if self._outbox is not None:
            marker = threading.Event()
            self._outbox.put(marker)
            marker.wait(timeout)

    @ray.method(concurrency_group="control")
    def set_workers(self, count: int, removed: list[int]) -> None:
        """The launcher's worker count (the default staleness bound follows it) and the
        workers it removed: each one's next reply says stop, after its push is handled."""
        with self._lock:
            self.n_workers = count
            self._counts = [*self._counts[-99:], (self.version, count)]
            self.removed = set(removed)
            for i in removed:
                self.mirrors.pop(i, None)  # 24.6 MB each, never read again
                if i in self.workers:
                    self.workers[i]["state"] = "removed"

    def _mirror(self, push: Push) -> None:
        if push.worker not in self.mirrors:
            self.mirrors[push.worker] = self._buffer()
        self.mirrors[push.worker].add(push.magno, push.actions, push.rewards)

    def _buffer(self) -> ReplayBuffer:
        """A worker's mirror; in learner mode the learner's buffer, so with its patches cut."""
        return ReplayBuffer(self.config.buffer_size, patches=self.config.mode == "learner")

    def _gather(self, push: Push) -> dict[str, np.ndarray] | None:
        """Learner mode: the batch the worker drew, from its mirror (None if it is not a
        valid draw: slots outside the buffer, counts not summing to the batch size)."""
        buffer = self.mirrors.get(push.worker)
        try:
            slots, counts = (np.asarray(a) for a in push.batch)
        except (TypeError, ValueError):
            return None
        if (buffer is None or slots.ndim != 1 or slots.shape != counts.shape or slots.dtype.kind not in "iu"
                or counts.dtype.kind not in "iu" or not len(slots) or slots.min() < 0 or slots.max() >= len(buffer)
                or int(counts.sum()) != self.config.batch_size or counts.min() < 1):
            return None
        return buffer.gather(slots, counts)

    # --- weights and control ---
    @ray.method(concurrency_group="control")
    def latest(self) -> tuple[WeightsTag, list]:
        """The newest weights: one ray.put per version, shared by everyone who asks. When
        versions come faster than a put takes (~2 ms; many workers), a version is published
        only once the previous publish is older than `publish_interval_s` (default: as long
        as the last put took), so publishing takes at most about half of the server's time;
        the tag is the published version, so staleness is still counted exactly. The
        synchronous mode (max_staleness 0) publishes every version."""
        with self._lock:
            version = self.version
            now = time.perf_counter()
            interval = self._put_s if self.publish_interval_s is None else self.publish_interval_s
            due = self.config.max_staleness == 0 or now - self._published_at >= interval
            if self._published is None or (self._published[0] != version and due):
                if self.shards:  # each shard's span, once every apply sent before this has run
                    self._published = (version, [shard.latest.remote() for shard in self.shards])
                else:  # (put serialises a copy at once, under the lock: no copy of our own is needed)
                    self._published = (version, [ray.put(Weights(version=version, flat=self.flat))])
                self._published_at, self._put_s = now, time.perf_counter() - now
            return WeightsTag(self.incarnation, self._published[0]), self._published[1]

    @ray.method(concurrency_group="control")
    def averaged_weights(self) -> tuple[WeightsTag, list]:
        """The tested policy's averaged weights (--ema-decay) now, as latest() gives the raw
        ones (the evaluator asks once per test: one put, or each shard's span)."""
        if not self.config.ema_decay:
            raise ValueError("this run keeps no averaged weights (--ema-decay 0)")
        with self._lock:
            version = self.version
            refs = ([shard.averaged.remote() for shard in self.shards] if self.shards
                    else [ray.put(Weights(version=version, flat=self.average.avg))])
        return WeightsTag(self.incarnation, version), refs

    @ray.method(concurrency_group="control")
    def register(self, worker: int, node: str, pid: int, restarts: int = 0) -> dict[str, Any]:
        """A worker (re)starting: how often it restarted, and its mirrored replay buffer.
        `restarts` is the count the worker knew, for a server that restarted since."""
        with self._lock:
            w = self.workers.setdefault(worker, {"episodes": 0, "restarts": 0})
            if w.get("pid") not in (None, 0, pid):
                w["restarts"] += 1
            w["restarts"] = max(w["restarts"], restarts)  # a push may have made the entry first
            w.update(node=node, pid=pid, last_heartbeat=time.time(), state="running")
            mirror = self.mirrors.get(worker)
            w["restored_transitions"] = len(mirror) if mirror is not None else 0
            return {"restarts": w["restarts"], "mirror": mirror.contents() if mirror is not None else None,
                    "perturbation": self.schedule.index_at(self.counters["episodes"])}

    @ray.method(concurrency_group="control")
    def restore_mirror(self, worker: int, magno: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """A worker re-uploading its buffer after this server restarted (mirrors are not checkpointed)."""
        buf = self._buffer()
        buf.add(magno, actions, rewards)
        with self._lock:
            self.mirrors[worker] = buf

    @ray.method(concurrency_group="control")
    def report_test(self, result: dict) -> None:
        """The evaluator's test (SPEC §9), at the episode and version it measured: its
        statistics into the log and history, every run's error into tests.jsonl."""
        values: dict[str, Any] = test_record(result)
        values.update({"eval/version": result["version"], "eval/episode": result["episode"],
                       "perf/eval_s": result.get("seconds", 0.0), "eval/perturbation": result.get("perturbation", -1),
                       "eval/large": int(bool(result.get("large"))), "eval/stimuli": result["n_stimuli"],
                       "eval/weights": result.get("weights", "raw")})
        with self._lock:
            self.history["large_tests" if result.get("large") else "tests"].append({"step": result["episode"], **values})
        runs = {"step": result["episode"], "weights": result.get("weights", "raw"), "large": bool(result.get("large")),
                "starts": result["starts"], "final": result["final"]}
        if "raw" in result:
            runs["raw_final"] = result["raw"]["final"]
        self._emit(("test", values, result["episode"], {"stats": None if result.get("large") else result["stats"],
                                                        "runs": runs}, False))

    @ray.method(concurrency_group="control")
    def save_checkpoint(self) -> dict:
        self._drain()  # the log holds every record up to the checkpoint's step
        return self._save()

    def _save(self) -> dict:
        """The periodic save (grad thread) and RequestCheckpoint (control thread) take turns;
        each copies the state when its turn comes, so the file's version only goes up."""
        with self._save_lock:
            with self._lock:
                version, counters = self.version, dict(self.counters)
                if self.shards:  # their states after every apply sent so far: this version's
                    pending = [shard.state.remote() for shard in self.shards]
                else:
                    weights, adam = self.flat.copy(), self.adam.state_dict()
                    averaged = self.average.avg.copy() if self.average is not None else None
            if self.shards:
                weights, adam, averaged = gather_state(ray.get(pending))
            ckpt = checkpoint.Checkpoint(config=self.config, version=version, weights=weights, adam=adam,
                                         layout=self.layout, counters=counters, run_id=self.run_id, averaged=averaged)
            try:
                path = checkpoint.save(ckpt, self.ckpt_path)
            except OSError as e:  # a full or failing disk: the previous checkpoint is intact (atomic rename)
                self.last_checkpoint["error"] = f"version {ckpt.version} not saved: {e.strerror or e}"
                print(f"checkpoint {self.last_checkpoint['error']}", file=sys.stderr, flush=True)
                return dict(self.last_checkpoint)
            self.last_checkpoint = {"path": str(path), "version": ckpt.version, "time": time.time()}
            if self.storage is not None:
                try:
                    self.storage.upload(path)
                    self.last_checkpoint["stored"] = self.storage.uri
                except Exception as e:  # noqa: BLE001 - the local checkpoint stands; the status says so
                    self.last_checkpoint["error"] = f"version {ckpt.version} not copied to {self.storage.uri}: {e}"
            return dict(self.last_checkpoint)

    @ray.method(concurrency_group="control")
    def request_stop(self) -> None:
        self.stop_requested = True

    @ray.method(concurrency_group="control")
    def status(self) -> Status:
        now = time.time()
        if self.shards:
            self._settle_applies("ready")  # the shards' versions as of now
        with self._lock:  # a consistent copy; the pushes change these dicts
            hist = dict(sorted(self.staleness_hist.items()))
            recent = list(self.recent)
            counters, version, n_workers = dict(self.counters), self.version, self.n_workers
            worker_copies = {i: dict(w) for i, w in self.workers.items()}
            last_test = dict(self.history["tests"][-1]) if self.history["tests"] else None
            last_large = dict(self.history["large_tests"][-1]) if self.history["large_tests"] else None
            throughput = self._throughput(now)
        total = sum(hist.values())
        keys = {k for r in recent for k, v in r.items() if isinstance(v, (int, float))}
        latest = {k: float(np.mean([r[k] for r in recent if k in r])) for k in sorted(keys)}
        workers = {}
        for i, w in sorted(worker_copies.items()):
            age = now - w.get("last_heartbeat", now)
            state = w.get("state", "running")
            workers[i] = {**w, "state": "lost" if age > HEARTBEAT_LOST_S and state != "removed" else state,
                          "heartbeat_age_s": age}
        done = bool(self.config.episodes and counters["episodes"] >= self.config.episodes)
        return {
            "run_id": self.run_id, "incarnation": self.incarnation, "pid": os.getpid(), "node": self.node,
            "state": "done" if done else "stopping" if self.stop_requested else "running",
            "version": version, "counters": counters, "episodes_target": self.config.episodes,
            "staleness": {"histogram": hist, "mean": sum(k * v for k, v in hist.items()) / total if total else 0.0,
                          "max": max(hist) if hist else 0, "bound": self.bound()},
            "throughput": throughput, "latest": latest, "workers": workers, "workers_target": n_workers,
            "writer_backlog": self._outbox.qsize() if self._outbox is not None else 0,
            # Little's law: pushes waiting = their mean wait x the rate they are taken at
            "push_backlog": latest.get("perf/queue_s", 0.0) * throughput["updates_per_s"], "mode": self.config.mode,
            "learner_device": self.learner_device(),
            "shards": [{"span": list(span), "version": v, "pid": pid}
                       for span, v, pid in zip(self.shard_spans, self.shard_versions, self.shard_pids)],
            "perturbation": self._perturbation_status(counters["episodes"]),
            "tests": last_test, "large_test": last_large,
            "checkpoint": dict(self.last_checkpoint), "restored_from": self.restored_from,
            "started": self.started,
        }

    def learner_device(self) -> str:
        """"cpu bf16", "cuda bf16", ...: where and how the learner computes; "" in gradients mode."""
        if self.config.mode != "learner":
            return ""
        return f"{self.device.type} {resolve_precision(self.config.precision, self.device.type)}"

    @ray.method(concurrency_group="control")
    def curves(self, max_points: int = 500) -> dict[str, list]:
        """Test errors (every evaluation) and training numbers (means over blocks of
        episodes, merged further to at most max_points)."""
        with self._lock:
            losses, tests = list(self.history["losses"]), list(self.history["tests"])
        merge = max(1, -(-len(losses) // max(1, max_points)))
        merged = [_merge(losses[i:i + merge]) for i in range(0, len(losses), merge)]
        return {"tests": tests, "losses": merged}

    def _throughput(self, now: float, window_s: float = 30.0) -> dict[str, float]:
        points = [p for p in self.rate_window if now - p[0] <= window_s]
        if len(points) < 2 or points[-1][0] <= points[0][0]:
            return {"episodes_per_s": 0.0, "updates_per_s": 0.0}
        dt = points[-1][0] - points[0][0]
        return {"episodes_per_s": (points[-1][1] - points[0][1]) / dt,
                "updates_per_s": (points[-1][2] - points[0][2]) / dt}

    @ray.method(concurrency_group="control")
    def close(self) -> None:
        if self._outbox is not None:
            self._outbox.put(None)
            self._writer.join(timeout=60)
        self.log.close()
        self.test_runs.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        if self.syncer is not None:
            self.syncer.stop()  # a last copy, with everything closed and flushed


def decode_gradient(gradient: Any, wire: str, shape: tuple) -> np.ndarray | None:
    """A push's gradient as float32, or None if it is not what the wire format says:
    "fp32": float32 of the network's size; "bf16": uint16 bfloat16 bit patterns (the top
    half of each float32, see encode_gradient)."""
    dtype = np.float32 if wire == "fp32" else np.uint16
    if not (isinstance(gradient, np.ndarray) and gradient.dtype == dtype and gradient.shape == shape):
        return None
    if wire == "fp32":
        return gradient
    return (gradient.astype(np.uint32) << 16).view(np.float32)


def encode_gradient(gradient: np.ndarray, wire: str) -> np.ndarray:
    """A worker's float32 gradient for the wire: unchanged, or rounded to bfloat16 (to
    nearest even, by torch) and sent as its uint16 bit patterns: 2.3 MB instead of 4.5."""
    if wire == "fp32":
        return gradient
    import torch

    return torch.from_numpy(gradient).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)


def actor_name(run_id: str) -> str:
    return f"aec-param-server-{run_id}"


def _restarted_by_ray() -> bool:
    """Whether Ray restarted this actor (False outside an actor, as in unit tests)."""
    context = ray.get_runtime_context() if ray.is_initialized() else None
    if not (context and context.get_actor_id()):
        return False
    with warnings.catch_warnings():  # Ray's property reads its own deprecated `actor_id` (Ray 2.61)
        warnings.simplefilter("ignore")
        return bool(context.was_current_actor_reconstructed)


def learner_cpus(config: Config) -> int:
    return config.torch_threads if config.mode == "learner" else 0


def learner_gpus(config: Config) -> int:
    """The GPU the learner reserves: one with learner_device cuda (the launcher resolves
    "auto" to cuda where its node has a GPU and torch sees CUDA)."""
    return 1 if config.mode == "learner" and config.learner_device == "cuda" else 0


def create(config: Config, run_id: str, resume: str, node_id: str, background_writes: bool = True,
           publish_interval_s: float | None = None, bundle: tuple | None = None):
    """The named, restartable actor, pinned to the launcher's node (where the run
    directory is), with no CPU reserved in gradients mode (applying Adam is a few ms per
    update) and `torch_threads` CPUs in learner mode (it computes every update).
    The pin is hard: Ray ignores a soft affinity for an actor that asks for no resources
    and picks a random node (ray-project/ray#25360); if the launcher's node dies, the
    launcher dies with it anyway. bundle=(placement group, index): the learner's CPUs are
    that bundle of a reservation made by the caller (a sweep's trial) instead."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy, PlacementGroupSchedulingStrategy

    actor_class = ray.remote(concurrency_groups={"grad": 1, "control": 4})(ParameterServer)
    where = (PlacementGroupSchedulingStrategy(bundle[0], placement_group_bundle_index=bundle[1]) if bundle
             else NodeAffinitySchedulingStrategy(node_id=node_id, soft=False))
    return actor_class.options(
        name=actor_name(run_id), num_cpus=learner_cpus(config), num_gpus=learner_gpus(config),
        max_restarts=-1, max_task_retries=-1,
        scheduling_strategy=where,
    ).remote(config, run_id, resume, background_writes, publish_interval_s)


def _block_mean(records: list[dict]) -> dict[str, float]:
    keys = {k for r in records for k in r if k.startswith(CURVE_PREFIXES)}
    out = {k: float(np.mean([r[k] for r in records if k in r])) for k in sorted(keys)}
    return {"episode": records[-1]["step"], "n": len(records), **out}


def _merge(blocks: list[dict]) -> dict[str, float]:
    if len(blocks) == 1:
        return blocks[0]
    n = sum(b["n"] for b in blocks)
    keys = {k for b in blocks for k in b if k not in ("episode", "n")}
    out = {k: sum(b[k] * b["n"] for b in blocks if k in b) / sum(b["n"] for b in blocks if k in b)
           for k in sorted(keys)}
    return {"episode": blocks[-1]["episode"], "n": n, **out}

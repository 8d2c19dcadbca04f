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

Restart: Ray restarts the actor after a crash; it then reloads the run's latest
checkpoint (its version never goes back past it) under a new incarnation.
"""

from __future__ import annotations

import collections
import os
import sys
import threading
import time
import uuid
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import ray

from aec_dist.config import Config
from aec_dist.interfaces import Push, PushReply, Status, WeightsTag
from aec_dist.learner import checkpoint
from aec_dist.learner.networks import AECNet, Weights, init_weights
from aec_dist.learner.replay import ReplayBuffer
from aec_dist.learner.update import Adam
from aec_dist.logs import JsonlLogger, TensorBoardLogger, WindowMeanLogger, read_jsonl, truncate_jsonl
from aec_dist.param_server.metrics import RunMetrics
from aec_dist.sim.head import JOINTS
from aec_dist.storage import RunStorage, Syncer

HEARTBEAT_LOST_S = 60.0
"""A worker silent for this long is reported lost."""
LOSS_BLOCK = 50
"""Training numbers enter the history as means over blocks of this many episodes."""
CURVE_PREFIXES = ("losses/", "rewards/", "errors/train_")
DROP_REASONS = ("stale", "nonfinite", "too_large", "restart", "budget", "malformed")


class ParameterServer:
    def __init__(self, config: Config, run_id: str, resume: str = ""):
        import torch

        torch.set_num_threads(1)
        self.config, self.run_id = config, run_id
        self.run_dir = Path(config.run_dir)
        self.ckpt_path = self.run_dir / checkpoint.FILE_NAME
        self.incarnation = uuid.uuid4().hex[:8]
        self.started = time.time()
        self._lock = threading.RLock()
        net = AECNet()
        self.layout = net.layout
        self.adam = Adam(net.n_params, net.n_ae_params, config.ae_lr, config.critic_lr)
        self.counters = {"episodes": 0, "updates_applied": 0, **{f"dropped_{r}": 0 for r in DROP_REASONS},
                         "restarts": 0}
        self.restored_from = ""
        source = self._checkpoint_to_restore(resume)
        if source is not None:
            ckpt = checkpoint.load(source, expected_layout=self.layout)
            self.flat, self.version = ckpt.weights, ckpt.version
            self.adam.load_state_dict(ckpt.adam)
            self.counters.update(ckpt.counters)
            self.restored_from = str(source)
        else:
            _, weights = init_weights(config.seed)
            self.flat, self.version = weights.flat, 0
        if _restarted_by_ray():  # counted with or without a checkpoint to restart from
            self.counters["restarts"] += 1
        self.node = ray.get_runtime_context().get_node_id() if ray.is_initialized() else ""
        self.stop_requested = False
        self.staleness_hist: collections.Counter[int] = collections.Counter()
        self.workers: dict[int, dict[str, Any]] = {}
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
        self.tensorboard = (WindowMeanLogger(TensorBoardLogger(
            self.run_dir / "tensorboard", purge_step=self.counters["episodes"] + 1 if source else None))
            if config.tensorboard else None)
        self.metrics = RunMetrics(run_id)
        self._published: tuple[int, list] | None = None
        self.storage = RunStorage(config.storage) if config.storage else None
        self.syncer = Syncer(self.storage, self.run_dir, config.storage_sync_s) if self.storage else None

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
        history: dict[str, list] = {"tests": [], "losses": []}
        path = self.run_dir / "metrics.jsonl"
        if path.is_file():
            block: list[dict] = []
            for r in read_jsonl(path):
                if "errors/test_pan" in r:
                    history["tests"].append(r)
                elif r.get("applied"):
                    block.append(r)
                    if len(block) == LOSS_BLOCK:
                        history["losses"].append(_block_mean(block))
                        block = []
        return history

    # --- the training path ---
    @ray.method(concurrency_group="grad")
    def push(self, push: Push) -> PushReply:
        now = time.time()
        with self._lock:
            worker = self.workers.setdefault(push.worker, {"episodes": 0, "restarts": 0, "node": "", "pid": 0})
            worker["last_heartbeat"] = now
            base = push.base
            reason = "applied"
            staleness = self.version - base.version
            if self.stop_requested or (self.config.episodes and self.counters["episodes"] >= self.config.episodes):
                reason = "budget"
            elif base.incarnation != self.incarnation:
                reason = "restart"
            elif staleness > self.config.max_staleness:
                reason = "stale"
            elif not (isinstance(push.gradient, np.ndarray) and push.gradient.dtype == np.float32
                      and push.gradient.shape == self.flat.shape):
                reason = "malformed"
            elif not np.isfinite(largest := float(np.abs(push.gradient).max())):
                reason = "nonfinite"
            elif largest > self.config.max_gradient:
                reason = "too_large"  # finite, but its square would overflow Adam's state (or nearly)
            if reason == "applied":
                self.adam.step(self.flat, push.gradient)
                self.version += 1
                self.counters["updates_applied"] += 1
                self.counters["episodes"] += 1
                self.staleness_hist[staleness] += 1
                worker["episodes"] += 1
                worker["last_staleness"] = staleness
                self._mirror(push)
                self.recent.append(push.summary)
                self._block.append({"step": self.counters["episodes"], **push.summary})
                if len(self._block) == LOSS_BLOCK:
                    self.history["losses"].append(_block_mean(self._block))
                    self._block = []
                self.rate_window.append((now, self.counters["episodes"], self.counters["updates_applied"]))
            else:
                self.counters[f"dropped_{reason}"] += 1
            rates = self._throughput(now)
        record = {**push.summary, "perf/staleness": staleness, "perf/episodes_per_s": rates["episodes_per_s"],
                  "perf/updates_per_s": rates["updates_per_s"], "worker": push.worker, "version": self.version,
                  "applied": reason == "applied", "reason": reason, "incarnation": self.incarnation}
        self.log.write(record, self.counters["episodes"])
        if self.tensorboard is not None:
            self.tensorboard.write(record, self.counters["episodes"])
        self.metrics.on_push(push.worker, reason, staleness, self.version, push.summary, rates)
        if reason == "applied" and self.version % self.config.checkpoint_every == 0:
            self._save()
        tag, ref = self.latest()
        done = self.stop_requested or bool(self.config.episodes and self.counters["episodes"] >= self.config.episodes)
        return PushReply(applied=reason == "applied", reason=reason, latest=tag, weights_ref=ref, stop=done)

    def _mirror(self, push: Push) -> None:
        if push.worker not in self.mirrors:
            self.mirrors[push.worker] = ReplayBuffer(self.config.buffer_size)
        self.mirrors[push.worker].add(push.magno, push.actions, push.rewards)

    # --- weights and control ---
    @ray.method(concurrency_group="control")
    def latest(self) -> tuple[WeightsTag, list]:
        """The newest weights: one ray.put per version, shared by everyone who asks."""
        with self._lock:
            version = self.version
            if self._published is None or self._published[0] != version:
                # (put serialises a copy at once, under the lock: no copy of our own is needed)
                self._published = (version, [ray.put(Weights(version=version, flat=self.flat))])
            return WeightsTag(self.incarnation, version), self._published[1]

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
            return {"restarts": w["restarts"], "mirror": mirror.contents() if mirror is not None else None}

    @ray.method(concurrency_group="control")
    def restore_mirror(self, worker: int, magno: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """A worker re-uploading its buffer after this server restarted (mirrors are not checkpointed)."""
        buf = ReplayBuffer(self.config.buffer_size)
        buf.add(magno, actions, rewards)
        with self._lock:
            self.mirrors[worker] = buf

    @ray.method(concurrency_group="control")
    def report_test(self, result: dict) -> None:
        """The evaluator's SPEC §9 test error, at the episode and version it measured."""
        values = {f"errors/test_{j}": result[j] for j in JOINTS}
        values.update({"eval/version": result["version"], "eval/episode": result["episode"],
                       "perf/eval_s": result.get("seconds", 0.0)})
        with self._lock:
            self.history["tests"].append({"step": result["episode"], **values})
        self.metrics.on_test(result)
        self.log.write(values, result["episode"])
        if self.tensorboard is not None:
            self.tensorboard.write_through(values, result["episode"])

    @ray.method(concurrency_group="control")
    def save_checkpoint(self) -> dict:
        return self._save()

    def _save(self) -> dict:
        """The periodic save (grad thread) and RequestCheckpoint (control thread) take turns;
        each copies the state when its turn comes, so the file's version only goes up."""
        with self._save_lock:
            with self._lock:
                ckpt = checkpoint.Checkpoint(config=self.config, version=self.version, weights=self.flat.copy(),
                                             adam=self.adam.state_dict(), layout=self.layout,
                                             counters=dict(self.counters), run_id=self.run_id)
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
        with self._lock:  # a consistent copy; the pushes change these dicts
            hist = dict(sorted(self.staleness_hist.items()))
            recent = list(self.recent)
            counters, version = dict(self.counters), self.version
            worker_copies = {i: dict(w) for i, w in self.workers.items()}
            last_test = dict(self.history["tests"][-1]) if self.history["tests"] else None
            throughput = self._throughput(now)
        total = sum(hist.values())
        keys = {k for r in recent for k in r}
        latest = {k: float(np.mean([r[k] for r in recent if k in r])) for k in sorted(keys)}
        workers = {}
        for i, w in sorted(worker_copies.items()):
            age = now - w.get("last_heartbeat", now)
            workers[i] = {**w, "state": "lost" if age > HEARTBEAT_LOST_S else w.get("state", "running"),
                          "heartbeat_age_s": age}
        done = bool(self.config.episodes and counters["episodes"] >= self.config.episodes)
        return {
            "run_id": self.run_id, "incarnation": self.incarnation, "pid": os.getpid(), "node": self.node,
            "state": "done" if done else "stopping" if self.stop_requested else "running",
            "version": version, "counters": counters, "episodes_target": self.config.episodes,
            "staleness": {"histogram": hist, "mean": sum(k * v for k, v in hist.items()) / total if total else 0.0,
                          "max": max(hist) if hist else 0, "bound": self.config.max_staleness},
            "throughput": throughput, "latest": latest, "workers": workers,
            "tests": last_test,
            "checkpoint": dict(self.last_checkpoint), "restored_from": self.restored_from,
            "started": self.started,
        }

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
        self.log.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        if self.syncer is not None:
            self.syncer.stop()  # a last copy, with everything closed and flushed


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


def create(config: Config, run_id: str, resume: str, node_id: str):
    """The named, restartable actor, pinned to the launcher's node (where the run
    directory is), with no CPU reserved: applying Adam is a few ms per update.
    The pin is hard: Ray ignores a soft affinity for an actor that asks for no resources
    and picks a random node (ray-project/ray#25360); if the launcher's node dies, the
    launcher dies with it anyway."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    actor_class = ray.remote(concurrency_groups={"grad": 1, "control": 4})(ParameterServer)
    return actor_class.options(
        name=actor_name(run_id), num_cpus=0, max_restarts=-1, max_task_retries=-1,
        scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=node_id, soft=False),
    ).remote(config, run_id, resume)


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

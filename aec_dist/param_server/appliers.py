"""How the parameter server turns an admitted push into new weights: one small interface,
three implementations (the --mode and --shards choices).

- LocalAdam: the worker's gradient, Adam here (the paper's scheme; --mode gradients).
- ShardedAdam: each of K weight shards applies its slice of the gradient (--shards K).
- CentralLearner: the push carries the episode and the batch the worker drew; the learner
  computes the gradient here on its newest weights, then Adam (--mode learner).

Each also publishes the weights (and the averaged ones, --ema-decay) and snapshots the state
for a checkpoint. The server decides (staleness, drops, versions) and calls these in order.
"""

from __future__ import annotations

import collections
import enum
import os
import sys
import threading
from typing import Any, Protocol

import numpy as np
import ray

from aec_dist.config import Config
from aec_dist.interfaces import DropReason, Push
from aec_dist.learner.networks import AECNet, Weights, make_network
from aec_dist.learner.optimiser import Adam, Polyak, lr_factor_at
from aec_dist.learner.precision import resolve_precision
from aec_dist.learner.update import compute_gradients
from aec_dist.param_server import policy
from aec_dist.param_server.mirrors import Mirrors
from aec_dist.param_server.modes import mode_of
from aec_dist.param_server.shard import create_shards, gather_state, shard_spans
from aec_dist.param_server.wire import decode_gradient

SHARD_INFLIGHT = 8
"""With --shards: applied pushes whose shard applies may still be running; beyond it the
server waits for the oldest (backpressure: the shards never fall far behind)."""


class Applier(Protocol):
    def admit(self, push: Push, staleness: int, bound: int) -> tuple[DropReason | None, Any]:
        """Under the server's lock: why not (None: admitted), and what compute() needs."""

    def compute(self, push: Push, admitted: Any) -> tuple[Any, dict[str, float]]:
        """Outside the lock: the gradient (or what stands for it) and the losses it reports."""

    def check(self, push: Push, gradient: Any) -> DropReason | None:
        """Under the lock: the gradient's magnitude."""

    def apply(self, push: Push, gradient: Any, version: int) -> None:
        """Under the lock: the weights become `version`."""

    def publish(self, version: int) -> list: ...

    def averaged(self, version: int) -> list: ...

    def snapshot(self, version: int) -> Any:
        """Under the lock: what state() needs to give this version's state later."""

    def state(self, snapshot: Any) -> tuple[np.ndarray, dict, np.ndarray | None]:
        """On the writer thread: (weights, Adam state, averaged weights) of the snapshot."""

    def settle(self, wait: Settle) -> None: ...

    def status(self) -> dict[str, Any]: ...


class Settle(enum.Enum):
    """How long `Applier.settle` waits for applies sent to the shards."""

    ALL = "all"
    """Every apply sent (the synchronous mode: its worker fetches exactly this version)."""
    BACKLOG = "backlog"
    """Those beyond SHARD_INFLIGHT pushes (the asynchronous push path)."""
    READY = "ready"
    """Only those finished, without waiting (status calls)."""


class LocalAdam:
    def __init__(self, config: Config, flat: np.ndarray, adam: Adam, averaged: np.ndarray | None, version: int):
        self.config, self.flat, self.adam = config, flat, adam
        self.average = (Polyak(flat if averaged is None else averaged, config.ema_decay, updates=version)
                        if config.ema_decay else None)

    def admit(self, push: Push, staleness: int, bound: int) -> tuple[DropReason | None, Any]:
        if staleness > bound:
            return DropReason.STALE, None
        gradient = decode_gradient(push.gradient, self.config.wire, self.flat.shape)
        return (DropReason.MALFORMED, None) if gradient is None else (None, gradient)

    def compute(self, push: Push, admitted: Any) -> tuple[Any, dict[str, float]]:
        return admitted, {}

    def check(self, push: Push, gradient: np.ndarray) -> DropReason | None:
        return policy.check_magnitude(policy.largest(gradient), self.config.max_gradient)

    def apply(self, push: Push, gradient: np.ndarray, version: int) -> None:
        cfg = self.config
        self.adam.step(self.flat, gradient, lr_factor_at(cfg, version))
        if self.average is not None:
            self.average.update(self.flat)

    def publish(self, version: int) -> list:
        return [ray.put(Weights(version=version, flat=self.flat))]  # put serialises a copy at once

    def averaged(self, version: int) -> list:
        return [ray.put(Weights(version=version, flat=self.average.avg))]

    def snapshot(self, version: int) -> Any:
        return (self.flat.copy(), self.adam.state_dict(),
                self.average.avg.copy() if self.average is not None else None)

    def state(self, snapshot: Any) -> tuple[np.ndarray, dict, np.ndarray | None]:
        return snapshot

    def settle(self, wait: Settle) -> None:
        pass

    def status(self) -> dict[str, Any]:
        return {"shards": []}


class CentralLearner(LocalAdam):
    """Learner mode: the episode goes into the worker's mirror (the learner's replay buffer),
    then one update on the batch the worker drew, computed on the newest weights (outside the
    lock: status and weight calls go on meanwhile). Never stale."""

    def __init__(self, config: Config, flat: np.ndarray, adam: Adam, averaged: np.ndarray | None, version: int,
                 mirrors: Mirrors):
        import torch

        super().__init__(config, flat, adam, averaged, version)
        # the launcher resolves learner_device "auto" (and reserves the GPU); a server made
        # without one computes on the CPU. Weights and Adam stay on the CPU (~1 ms here).
        device = config.learner_device if config.learner_device != "auto" else "cpu"
        if device == "cuda" and not torch.cuda.is_available():
            raise RuntimeError("learner_device cuda: torch in the parameter server sees no CUDA device "
                               f"(torch {torch.__version__}: a CPU-only build?)")
        self.device = torch.device(device)
        self.net = make_network(config.network).to(self.device)
        self.mirrors = mirrors

    def admit(self, push: Push, staleness: int, bound: int) -> tuple[DropReason | None, Any]:
        self.mirrors.add(push.worker, push.magno, push.actions, push.rewards)  # before the draw, as the worker
        batch = self.mirrors.gather(push.worker, push.batch, self.config.batch_size)
        return (DropReason.MALFORMED, None) if batch is None else (None, batch)

    def compute(self, push: Push, batch: Any) -> tuple[Any, dict[str, float]]:
        import time

        start = time.perf_counter()
        self.net.set_flat(self.flat)
        cfg = self.config
        gradient, losses = compute_gradients(self.net, batch, cfg.precision, huber_delta=cfg.huber_delta,
                                             critic_clip=cfg.critic_clip, impl=cfg.update_impl)
        return gradient, {**losses, "perf/learner_update_s": time.perf_counter() - start}

    def device_text(self) -> str:
        """"cpu bf16", "cuda bf16", ...: where and in what arithmetic the learner computes."""
        return f"{self.device.type} {resolve_precision(self.config.precision, self.device.type)}"


class ShardedAdam:
    """--shards K: the weights, Adam state and averaged weights live in K WeightShard actors
    (see shard.py); each fetches its slice of an applied push from the worker's object store."""

    def __init__(self, config: Config, net: AECNet, flat: np.ndarray, adam: Adam, averaged: np.ndarray | None,
                 version: int):
        self.config = config
        self.spans = shard_spans(mode_of(config).shards, net)
        self.shards = create_shards(self.spans, net, flat, adam.state_dict(), config, version, averaged)
        self.versions = [version] * len(self.shards)  # each shard's last confirmed apply
        self.pids = ray.get([shard.pid.remote() for shard in self.shards])
        self._applies: collections.deque[list] = collections.deque()
        self._applies_lock = threading.Lock()  # the push thread and status() collect them

    def admit(self, push: Push, staleness: int, bound: int) -> tuple[DropReason | None, Any]:
        if staleness > bound:
            return DropReason.STALE, None
        return (None, None) if policy.check_shard_refs(push, len(self.shards)) else (DropReason.MALFORMED, None)

    def compute(self, push: Push, admitted: Any) -> tuple[Any, dict[str, float]]:
        return None, {}

    def check(self, push: Push, gradient: Any) -> DropReason | None:
        return policy.check_magnitude(push.gradient_max, self.config.max_gradient)

    def apply(self, push: Push, gradient: Any, version: int) -> None:
        self._applies.append([shard.apply.remote(version, [ref]) for shard, ref in zip(self.shards, push.gradient_refs)])

    def publish(self, version: int) -> list:
        return [shard.latest.remote() for shard in self.shards]  # each span once the applies before it ran

    def averaged(self, version: int) -> list:
        return [shard.averaged.remote() for shard in self.shards]

    def snapshot(self, version: int) -> Any:
        return version, [shard.state.remote() for shard in self.shards]  # after every apply sent so far

    def state(self, snapshot: Any) -> tuple[np.ndarray, dict, np.ndarray | None]:
        version, refs = snapshot
        states = ray.get(refs)
        behind = [s["version"] for s in states if s["version"] != version]
        if behind:  # cannot happen while every shard applies every push in order: say so if it does
            raise RuntimeError(f"the shards are at versions {[s['version'] for s in states]}, not {version}")
        return gather_state(states)

    def settle(self, wait: Settle) -> None:
        """Collect the shards' finished applies, oldest first, waiting for ALL (the
        synchronous mode: its worker then fetches exactly this version), for the
        BACKLOG beyond SHARD_INFLIGHT pushes, or only taking those READY. An apply that
        failed (a shard died, or a slice was lost with its worker before the shard fetched
        it) would leave the shards at different versions: this process ends instead, and
        Ray restarts the server from its checkpoint with new shards (as after a killed
        server). Status calls only take what is "ready", and not while the push thread waits."""
        if not self._applies_lock.acquire(blocking=wait is not Settle.READY):
            return
        try:
            while self._applies:
                refs = self._applies[0]
                if not (wait is Settle.ALL or (wait is Settle.BACKLOG and len(self._applies) > SHARD_INFLIGHT)):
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
                self.versions = versions
        finally:
            self._applies_lock.release()

    def status(self) -> dict[str, Any]:
        return {"shards": [{"span": list(span), "version": v, "pid": pid}
                           for span, v, pid in zip(self.spans, self.versions, self.pids)]}


def create(config: Config, net: AECNet, flat: np.ndarray, adam: Adam, averaged: np.ndarray | None, version: int,
           mirrors: Mirrors) -> Applier:
    mode = mode_of(config)
    if mode.learner:
        return CentralLearner(config, flat, adam, averaged, version, mirrors)
    if mode.shards > 1:
        return ShardedAdam(config, net, flat, adam, averaged, version)
    return LocalAdam(config, flat, adam, averaged, version)

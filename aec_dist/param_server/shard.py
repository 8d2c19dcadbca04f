"""A sharded parameter server (`--shards K`): the weights split into K contiguous spans at
network-part boundaries (the four autoencoders, the three critics), each span and its
Adam state in an actor of its own.

The parameter server stays the one place that decides: it counts episodes, checks
staleness, mirrors replay buffers, logs and checkpoints, and numbers the versions. A
worker puts its gradient as K slices in its own object store and pushes their
references with the episode; for an applied push the server tells each shard to apply
its slice as version v, and each shard fetches its slice from the worker directly: the
gradient bytes, the Adam arithmetic and the weights a worker fetches are spread over the
shards, none of them through the server. Every shard applies the same sequence of
updates in the server's order (Ray runs one caller's calls to an actor in order), so the
weights are those of one unsharded server, bit for bit (Adam is elementwise).

A shard is created by the server and dies with it; a shard that dies makes the server
restart from its checkpoint (as a killed server does), so no shard is ever behind the
others.
"""

from __future__ import annotations

import numpy as np
import ray

from aec_dist.config import Config
from aec_dist.learner.networks import AECNet, make_network
from aec_dist.learner.optimiser import Adam, Polyak, lr_factor_at
from aec_dist.param_server.wire import decode_gradient


def network_parts(net: AECNet) -> list[tuple[str, int]]:
    """(part, parameter count) in the flat layout's order: ae.parvo_fine, ..., critic.vergence."""
    parts: list[tuple[str, int]] = []
    for name, shape in net.layout:
        part = ".".join(name.split(".")[:2])
        size = int(np.prod(shape))
        if parts and parts[-1][0] == part:
            parts[-1] = (part, parts[-1][1] + size)
        else:
            parts.append((part, size))
    return parts


def shard_spans(n_shards: int, net: AECNet | None = None) -> list[tuple[int, int]]:
    """K contiguous [lo, hi) spans of the flat vector, each a run of whole network parts,
    with the largest as small as it can be (the busiest shard sets the pace)."""
    sizes = [size for _, size in network_parts(net or make_network())]
    if not 1 <= n_shards <= len(sizes):
        raise ValueError(f"shards must be in 1..{len(sizes)} (the network has {len(sizes)} parts), got {n_shards}")
    ends = np.cumsum([0, *sizes])
    # best[k][i]: the smallest possible largest span covering the first i parts with k spans
    inf = float("inf")
    best = [[inf] * (len(sizes) + 1) for _ in range(n_shards + 1)]
    cut = [[0] * (len(sizes) + 1) for _ in range(n_shards + 1)]
    best[0][0] = 0
    for k in range(1, n_shards + 1):
        for i in range(k, len(sizes) + 1):
            for j in range(k - 1, i):
                value = max(best[k - 1][j], ends[i] - ends[j])
                if value < best[k][i]:
                    best[k][i], cut[k][i] = value, j
    bounds, i = [len(sizes)], len(sizes)
    for k in range(n_shards, 0, -1):
        i = cut[k][i]
        bounds.append(i)
    bounds.reverse()
    return [(int(ends[a]), int(ends[b])) for a, b in zip(bounds[:-1], bounds[1:])]


class WeightShard:
    """One span of the weights, its Adam state and its averaged weights (--ema-decay):
    applies slices in the order it is told."""

    def __init__(self, span: tuple[int, int], weights: np.ndarray, adam_state: dict, sizes: list[int],
                 n_ae_params: int, config: Config, version: int, averaged: np.ndarray | None = None):
        """sizes, n_ae_params: the whole vector's parameter tensors and autoencoder count (AECNet's)."""
        import torch

        torch.set_num_threads(1)  # as the server's Adam: the kernel's blocks, and so its rounding, are the same
        self.lo, self.hi = span
        self.config = config
        self.flat = np.array(weights[self.lo:self.hi], dtype=np.float32)  # its own copy
        ends = np.cumsum([0, *sizes])
        sizes = [int(b - a) for a, b in zip(ends[:-1], ends[1:]) if self.lo <= a and b <= self.hi]
        ae_in_span = min(max(n_ae_params - self.lo, 0), self.hi - self.lo)
        self.adam = Adam(sizes, ae_in_span, config.ae_lr, config.critic_lr)  # per tensor, as the whole vector's
        self.adam.load_state_dict({"step": adam_state["step"], "exp_avg": adam_state["exp_avg"][self.lo:self.hi],
                                   "exp_avg_sq": adam_state["exp_avg_sq"][self.lo:self.hi]})
        self.average = (Polyak((weights if averaged is None else averaged)[self.lo:self.hi], config.ema_decay,
                               updates=version) if config.ema_decay else None)
        self.version, self.wire = version, config.wire

    def apply(self, version: int, slices: list) -> int:
        """Adam on this span's slice of an applied push (its ObjectRef, in a list so that
        the fetch happens here); returns the version now held."""
        gradient = decode_gradient(ray.get(slices[0]), self.wire, self.flat.shape)
        if gradient is None:  # the server checked the push; only a broken worker sends this
            raise ValueError(f"shard [{self.lo}, {self.hi}): the slice of version {version} is malformed")
        cfg = self.config
        self.adam.step(self.flat, gradient, lr_factor_at(cfg, version))
        if self.average is not None:
            self.average.update(self.flat)
        self.version = version
        return version

    def pid(self) -> int:
        import os

        return os.getpid()

    def latest(self) -> tuple[int, np.ndarray]:
        """(version, this span's weights): run after every apply the server sent before asking."""
        return self.version, self.flat

    def averaged(self) -> tuple[int, np.ndarray]:
        """(version, this span's averaged weights), as latest()."""
        return self.version, (self.average.avg if self.average is not None else self.flat).copy()

    def state(self) -> dict:
        """For a checkpoint: run after every apply the server sent before asking."""
        return {"version": self.version, "weights": self.flat.copy(), **self.adam.state_dict(),
                "averaged": self.average.avg.copy() if self.average is not None else None}


def create_shards(spans: list[tuple[int, int]], net: AECNet, weights: np.ndarray, adam_state: dict, config: Config,
                  version: int, averaged: np.ndarray | None = None) -> list:
    """The server's shards, spread over the cluster's nodes (no CPU reserved: applying a
    slice is a fraction of a millisecond of Adam and a fetch). Not restartable: the server
    restarts instead (see the module's docstring)."""
    actor_class = ray.remote(WeightShard)
    weights_ref = ray.put(weights)
    state_ref = ray.put(adam_state)
    return [actor_class.options(num_cpus=0, max_restarts=0, scheduling_strategy="SPREAD").remote(
        span, weights_ref, state_ref, net.sizes, net.n_ae_params, config, version, averaged)
        for span in spans]


def gather_state(states: list[dict]) -> tuple[np.ndarray, dict, np.ndarray | None]:
    """The shards' states (in span order) joined into the unsharded weights, Adam state and
    averaged weights (None without --ema-decay)."""
    import torch

    weights = np.concatenate([s["weights"] for s in states])
    adam = {"step": max(s["step"] for s in states), "exp_avg": torch.cat([s["exp_avg"] for s in states]),
            "exp_avg_sq": torch.cat([s["exp_avg_sq"] for s in states])}
    averaged = (np.concatenate([s["averaged"] for s in states]) if all(s["averaged"] is not None for s in states)
                else None)
    return weights, adam, averaged

"""The optimiser of one update (SPEC §7): Adam on the flat parameter vector with the two
learning-rate groups, the learning-rate schedule, and the Polyak-averaged weights of the
tested policy. The single-process trainer, the parameter server's applier and a weight
shard all step with these."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import torch


def lr_factor(schedule: str, final: float, step: int, total: int) -> float:
    """The learning rates' factor at update `step` (1-based) of `total`: 1 throughout for
    "constant"; from 1 down to `final` at `total` (and after) for "linear" and "cosine"."""
    if schedule == "constant" or total <= 0:
        return 1.0
    x = min(max(step - 1, 0) / total, 1.0)
    if schedule == "linear":
        return 1.0 - (1.0 - final) * x
    if schedule == "cosine":
        return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * x))
    raise ValueError(f"unknown lr_schedule {schedule!r}")


def lr_factor_at(cfg: Any, update: int) -> float:
    """lr_factor of a Config's schedule (--lr-schedule, --lr-final, --lr-decay-episodes) at `update`."""
    return lr_factor(cfg.lr_schedule, cfg.lr_final, update, cfg.lr_decay_episodes)


class Polyak:
    """The averaged weights of the tested policy: avg <- d avg + (1 - d) w after every update,
    with d ramped up as min(decay, (1 + t) / (10 + t)) so early averages do not cling to the
    random start (the usual warm-up of an exponential moving average)."""

    def __init__(self, weights: np.ndarray, decay: float, updates: int = 0):
        self.decay = decay
        self.updates = updates
        self.avg = np.array(weights, dtype=np.float32, copy=True)

    def update(self, weights: np.ndarray) -> None:
        self.updates += 1
        d = min(self.decay, (1 + self.updates) / (10 + self.updates))
        torch.from_numpy(self.avg).lerp_(torch.from_numpy(weights), 1.0 - d)


class Adam:
    """torch.optim.Adam(fused=True) on the flat parameter vector, with two learning-rate
    groups (autoencoders, critics): torch's fused CPU kernel over a view of each parameter
    tensor (0.9 ms for the 48 tensors' 1.1 M parameters here, where the single-tensor path's eight passes
    took 3.9 ms), bit for bit what torch.optim.Adam(fused=True) computes on the network's
    parameters, moments included. Per tensor, because the kernel's last partial vector of
    a tensor rounds differently from the rest: so any run of whole tensors (a --shards
    shard) computes exactly what the whole vector does.

    sizes: the parameter tensors' element counts, in the vector's order (AECNet.sizes);
    the first n_ae_params elements (whole tensors) are the autoencoders'."""

    def __init__(self, sizes: list[int], n_ae_params: int, ae_lr: float, critic_lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        n_params = sum(sizes)
        ends = np.cumsum([0, *sizes])
        if n_ae_params not in ends:
            raise ValueError(f"the autoencoders' {n_ae_params} parameters must end at a tensor boundary")
        tensors = [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:])]
        self.groups = [([t for t in tensors if t.stop <= n_ae_params], ae_lr),
                       ([t for t in tensors if t.start >= n_ae_params], critic_lr)]
        self.betas, self.eps = betas, eps
        self.step_count = 0
        self.exp_avg = torch.zeros(n_params)
        self.exp_avg_sq = torch.zeros(n_params)
        # the moments' views, made once (load_state_dict copies into the same storage)
        self._moments = [([self.exp_avg[t] for t in tensors], [self.exp_avg_sq[t] for t in tensors])
                         for tensors, _ in self.groups]

    def step(self, params: np.ndarray, grad: np.ndarray, lr_scale: float = 1.0) -> None:
        """Update params (float32 numpy vector) in place; grad is only read. lr_scale: the
        learning-rate schedule's factor for this step (lr_factor)."""
        self.step_count += 1
        with warnings.catch_warnings():  # a read-only gradient (Ray's zero-copy) is only read
            warnings.simplefilter("ignore", UserWarning)
            p_all, g_all = torch.from_numpy(params), torch.from_numpy(grad)
        step = torch.tensor(float(self.step_count))
        for (tensors, lr), (exp_avg, exp_avg_sq) in zip(self.groups, self._moments):
            if tensors:
                torch._fused_adam_([p_all[t] for t in tensors], [g_all[t] for t in tensors], exp_avg, exp_avg_sq, [],
                                   [step] * len(tensors), lr=lr * lr_scale, beta1=self.betas[0], beta2=self.betas[1],
                                   weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step_count, "exp_avg": self.exp_avg.clone(), "exp_avg_sq": self.exp_avg_sq.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["exp_avg"].shape != self.exp_avg.shape or state["exp_avg_sq"].shape != self.exp_avg_sq.shape:
            raise ValueError("Adam state does not match the parameter count")
        self.step_count = int(state["step"])
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])

"""Losses, gradients and the Adam step (SPEC §6-§7), pure torch.

`compute_gradients` and `Adam.step` are the two halves of one update, split so the
same code runs in a simulator worker (gradients), a parameter server (Adam), a
single-process trainer (both) or a test.
"""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from aec_dist.learner.networks import CRITIC_PATHWAY, GRID, PATCH, PATHWAYS, SCALES, STRIDE, AECNet
from aec_dist.sim.head import JOINTS


def _autocast(precision: str):
    if precision == "bf16":
        return torch.autocast("cpu", dtype=torch.bfloat16)
    return contextlib.nullcontext()


def patch_matrices(magno: torch.Tensor) -> torch.Tensor:
    """(B, 2 scales, 12, 32, 32) uint8 -> (2 scales, B * 49, 768) float32 in [-1, 1]: the
    magno patches, each row one 8x8 patch flattened as (channel, y, x). The patches are
    cut while still uint8 (a quarter of the bytes to move), then converted once."""
    b = magno.shape[0]
    u = magno.unfold(3, PATCH, STRIDE).unfold(4, PATCH, STRIDE)  # (B, 2, 12, 7, 7, 8, 8)
    rows = u.permute(1, 0, 3, 4, 2, 5, 6).reshape(2, b * GRID * GRID, 12 * PATCH * PATCH)
    return rows.to(torch.float32).mul_(1 / 127.5).sub_(1.0)


PARVO_COLUMNS = slice(6 * PATCH * PATCH, 12 * PATCH * PATCH)
"""The parvo input [L_t, R_t] is magno channels 6..11: these columns of a magno patch row
(a strided view, no copy)."""


def autoencode(net: AECNet, magno: torch.Tensor, precision: str = "fp32", per_sample: bool = False
               ) -> tuple[dict[str, list[torch.Tensor]], dict[str, torch.Tensor]]:
    """magno: (B, 2 scales, 12, 32, 32) uint8 -> codes per pathway (one per scale, (B, 49,
    code)) and the reconstruction loss per pathway_scale: the batch mean, or each
    sample's, (B,), if per_sample."""
    b = magno.shape[0]
    rows = patch_matrices(magno)
    codes: dict[str, list[torch.Tensor]] = {}
    recon_loss: dict[str, torch.Tensor] = {}
    for pathway in PATHWAYS:
        codes[pathway] = []
        for s, scale in enumerate(SCALES):
            p = rows[s] if pathway == "magno" else rows[s][:, PARVO_COLUMNS]
            with _autocast(precision):
                code, recon = net.ae[f"{pathway}_{scale}"](p)
            codes[pathway].append(code.float().reshape(b, GRID * GRID, -1))
            if per_sample:
                recon_loss[f"{pathway}_{scale}"] = (recon.float() - p).pow_(2).reshape(b, -1).mean(dim=1)
            else:
                recon_loss[f"{pathway}_{scale}"] = F.mse_loss(recon.float(), p)
    return codes, recon_loss


def pathway_loss(recon_loss: dict[str, torch.Tensor], pathway: str) -> torch.Tensor:
    """l of SPEC §6: the mean over the pathway's two scales."""
    return (recon_loss[f"{pathway}_fine"] + recon_loss[f"{pathway}_coarse"]) / 2


def q_values(net: AECNet, codes: dict[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Each joint's Q-values (B, 9); the critics read the codes with the gradient stopped."""
    return {j: net.critic[j]([c.detach() for c in codes[CRITIC_PATHWAY[j]]]) for j in JOINTS}


def losses(net: AECNet, batch: dict[str, np.ndarray], precision: str = "fp32") -> dict[str, torch.Tensor]:
    """batch: magno (B, 2, 12, 32, 32) uint8, actions (B, 3) int64, rewards (B, 3) float32."""
    codes, recon_loss = autoencode(net, torch.from_numpy(batch["magno"]), precision)
    out = {f"ae_{name}": loss for name, loss in recon_loss.items()}
    for pathway in PATHWAYS:
        out[f"ae_{pathway}"] = pathway_loss(recon_loss, pathway)
    actions = torch.from_numpy(batch["actions"])
    rewards = torch.from_numpy(batch["rewards"])
    for i, (joint, q) in enumerate(q_values(net, codes).items()):
        taken = q.gather(1, actions[:, i:i + 1]).squeeze(1)
        out[f"critic_{joint}"] = F.huber_loss(taken, rewards[:, i])  # gamma = 0: target = reward
    return out


def total_loss(parts: dict[str, torch.Tensor]) -> torch.Tensor:
    """What the gradient is taken of: both pathways' losses and the three critics' losses
    (the per-scale entries are parts of the pathway losses, reported only)."""
    return sum(parts[f"ae_{p}"] for p in PATHWAYS) + sum(parts[f"critic_{j}"] for j in JOINTS)


def compute_gradients(net: AECNet, batch: dict[str, np.ndarray], precision: str = "fp32"
                      ) -> tuple[np.ndarray, dict[str, float]]:
    """The gradient of all losses w.r.t. the net's current parameters, as one float32
    vector in the net's layout order, and the loss values (`losses/...`)."""
    parts = losses(net, batch, precision)
    grads = torch.autograd.grad(total_loss(parts), list(net.parameters()))
    flat = torch.cat([g.reshape(-1) for g in grads]).numpy()
    metrics = {f"losses/{k}": float(v.detach()) for k, v in parts.items()}
    return flat, metrics


class Adam:
    """torch.optim.Adam (single-tensor path, same operations in the same order) on the
    flat parameter vector, with two learning-rate groups: autoencoders, critics."""

    def __init__(self, n_params: int, n_ae_params: int, ae_lr: float, critic_lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8):
        self.groups = [(slice(0, n_ae_params), ae_lr), (slice(n_ae_params, n_params), critic_lr)]
        self.betas, self.eps = betas, eps
        self.step_count = 0
        self.exp_avg = torch.zeros(n_params)
        self.exp_avg_sq = torch.zeros(n_params)

    def step(self, params: np.ndarray, grad: np.ndarray) -> None:
        """Update params (float32 numpy vector) in place."""
        beta1, beta2 = self.betas
        self.step_count += 1
        step = float(self.step_count)
        if not grad.flags.writeable:  # e.g. zero-copy from Ray's object store
            grad = grad.copy()
        p_all, g_all = torch.from_numpy(params), torch.from_numpy(grad)
        for sl, lr in self.groups:
            param, g, m, v = p_all[sl], g_all[sl], self.exp_avg[sl], self.exp_avg_sq[sl]
            m.lerp_(g, 1 - beta1)
            v.mul_(beta2).addcmul_(g, g, value=1 - beta2)
            step_size = lr / (1 - beta1 ** step)
            denom = (v.sqrt() / (1 - beta2 ** step) ** 0.5).add_(self.eps)
            param.addcdiv_(m, denom, value=-step_size)

    def state_dict(self) -> dict[str, Any]:
        return {"step": self.step_count, "exp_avg": self.exp_avg.clone(), "exp_avg_sq": self.exp_avg_sq.clone()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state["exp_avg"].shape != self.exp_avg.shape or state["exp_avg_sq"].shape != self.exp_avg_sq.shape:
            raise ValueError("Adam state does not match the parameter count")
        self.step_count = int(state["step"])
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])

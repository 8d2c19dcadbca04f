"""Losses, gradients and the Adam step (SPEC §6-§7), pure torch.

`compute_gradients` and `Adam.step` are the two halves of one update, split so the
same code runs in a simulator worker (gradients), a parameter server (Adam), a
single-process trainer (both) or a test.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from aec_dist.learner.networks import (
    CRITIC_PATHWAY,
    GRID,
    PATCH,
    PATHWAYS,
    SCALES,
    SLOPE,
    STRIDE,
    AECNet,
    PatchAutoencoder,
)
from aec_dist.sim.head import JOINTS

COMPUTE_DTYPE = {"fp32": torch.float32, "bf16": torch.bfloat16}


@functools.cache
def resolve_precision(precision: str) -> str:
    """"auto" -> "bf16" on a CPU with native bf16 products (AMX or AVX512-BF16: there the
    update is ~2x faster and learns the same, benchmarks/results/learning), else "fp32"
    (emulated bf16 is slower than fp32)."""
    if precision != "auto":
        return precision
    try:
        native = torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported()
    except AttributeError:  # a torch without these probes: stay safe
        native = False
    return "bf16" if native else "fp32"


def pixel_patches(magno: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(B, 2 scales, 12, 32, 32) uint8 -> (2 scales, B * 49, 768) pixel values: the magno
    patches, each row one 8x8 patch flattened as (channel, y, x). Converted first (a
    contiguous pass over a third of the bytes), then cut (measured fastest here)."""
    b = magno.shape[0]
    u = magno.to(dtype).unfold(3, PATCH, STRIDE).unfold(4, PATCH, STRIDE)  # (B, 2, 12, 7, 7, 8, 8)
    return u.permute(1, 0, 3, 4, 2, 5, 6).reshape(2, b * GRID * GRID, 12 * PATCH * PATCH)


def patch_matrices(magno: torch.Tensor) -> torch.Tensor:
    """The same patches in the networks' input range [-1, 1] (float32)."""
    return pixel_patches(magno).mul_(1 / PIXEL).sub_(1.0)


PARVO_COLUMNS = slice(6 * PATCH * PATCH, 12 * PATCH * PATCH)
"""The parvo input [L_t, R_t] is magno channels 6..11: these columns of a magno patch row
(a strided view, no copy)."""


def _patches(rows: torch.Tensor, pathway: str, s: int) -> torch.Tensor:
    return rows[s] if pathway == "magno" else rows[s][:, PARVO_COLUMNS]


@torch.no_grad()
def autoencode(net: AECNet, magno: torch.Tensor) -> tuple[dict[str, list[torch.Tensor]], dict[str, torch.Tensor]]:
    """For acting (always fp32: the reward is a small difference of two losses).
    magno: (B, 2 scales, 12, 32, 32) uint8 -> codes per pathway (one per scale, (B, 49,
    code)) and each sample's reconstruction loss per pathway_scale, (B,)."""
    b = magno.shape[0]
    rows = patch_matrices(magno)
    codes: dict[str, list[torch.Tensor]] = {}
    recon_loss: dict[str, torch.Tensor] = {}
    for pathway in PATHWAYS:
        codes[pathway] = []
        for s, scale in enumerate(SCALES):
            p = _patches(rows, pathway, s)
            code, recon = net.ae[f"{pathway}_{scale}"](p)
            codes[pathway].append(code.reshape(b, GRID * GRID, -1))
            recon_loss[f"{pathway}_{scale}"] = (recon - p).pow_(2).reshape(b, -1).mean(dim=1)
    return codes, recon_loss


def pathway_loss(recon_loss: dict[str, torch.Tensor], pathway: str) -> torch.Tensor:
    """l of SPEC §6: the mean over the pathway's two scales."""
    return (recon_loss[f"{pathway}_fine"] + recon_loss[f"{pathway}_coarse"]) / 2


def q_values(net: AECNet, codes: dict[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Each joint's Q-values (B, 9); the critics read the codes with the gradient stopped."""
    return {j: net.critic[j]([c.detach() for c in codes[CRITIC_PATHWAY[j]]]) for j in JOINTS}


def _leaky_backward(grad: torch.Tensor, activation: torch.Tensor) -> torch.Tensor:
    """grad * LeakyReLU'(z), read off the activation (its sign is z's)."""
    return torch.ops.aten.leaky_relu_backward(grad, activation, SLOPE, True)


PIXEL = 127.5
"""Patches enter the update as raw pixel values x (0..255, exact in bf16); the network's
input p = x / 127.5 - 1 is folded into the first layer's weights and the target into
the decoder's, so no pass over the patch matrix is spent on scaling."""


def autoencoder_gradients(ae: PatchAutoencoder, x: torch.Tensor, weight: float
                          ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """Forward and backward of one patch autoencoder by hand: seven GEMMs on the pixel
    patch matrix x (N, K), a copy, a dot and a GEMV over it, no autograd graph. Returns
    the MSE (in [-1, 1] units, as SPEC §6), the codes (N, code) and the gradients of
    weight * MSE w.r.t. (enc1.weight, enc1.bias, enc2.weight, enc2.bias, dec.weight,
    dec.bias), in fp32.

    In bf16, x, activations and GEMM outputs are bf16 (the GEMMs accumulate in fp32);
    the weights stay fp32 and are cast for the products; gradients come out fp32."""
    dt = x.dtype
    w1, b1 = ae.enc1.weight.detach(), ae.enc1.bias.detach()
    w2, b2 = ae.enc2.weight.detach(), ae.enc2.bias.detach()
    w3, b3 = ae.dec.weight.detach(), ae.dec.bias.detach()
    # z1 = w1 (x / 127.5 - 1) + b1 = (w1 / 127.5) x + (b1 - w1 1)
    a1 = F.leaky_relu(torch.addmm((b1 - w1.sum(1)).to(dt), x, (w1 / PIXEL).t().to(dt)), SLOPE)
    a2 = F.leaky_relu(torch.addmm(b2.to(dt), a1, w2.t().to(dt)), SLOPE)  # the codes
    n, code = a2.shape
    # Reconstruction in pixel units, 127.5 (w3 a2 + b3 + 1), minus x, in one GEMM: the bias
    # rides on a column of ones, x enters as the GEMM's C with beta = -1.
    a2_ones = torch.ones(n, code + 1, dtype=dt)
    a2_ones[:, :code] = a2
    w3_b3 = torch.cat([w3, (b3 + 1)[:, None]], dim=1).mul_(PIXEL).to(dt)
    diff = torch.addmm(x, a2_ones, w3_b3.t(), beta=-1)  # 127.5 * (reconstruction - p)
    flat = diff.view(-1)
    # (bf16 dot is slow on the CPU; the bf16 sum of squares is ~0.3 % off, reporting only)
    squares = torch.dot(flat, flat) if dt == torch.float32 else flat.square().sum()
    mse = squares.float() / (PIXEL**2 * flat.numel())
    scale = 2.0 * weight / (PIXEL * flat.numel())  # d(weight * MSE)/d(reconstruction) = scale * diff
    ones = torch.ones(n, dtype=dt)
    g_w3, g_b3 = torch.mm(diff.t(), a2), torch.mv(diff.t(), ones)
    d = _leaky_backward(torch.mm(diff, w3.to(dt)), a2)
    g_w2, g_b2 = torch.mm(d.t(), a1), torch.mv(d.t(), ones)
    d = _leaky_backward(torch.mm(d, w2.to(dt)), a1)
    g_b1 = torch.mv(d.t(), ones).float().mul_(scale)
    # dz1^T p = dz1^T x / 127.5 - db1 (x) 1
    g_w1 = torch.mm(d.t(), x).float().mul_(scale / PIXEL).sub_(g_b1[:, None])
    grads = [g_w1, g_b1] + [g.float().mul_(scale) for g in (g_w2, g_b2, g_w3, g_b3)]
    return mse, a2, grads


def compute_gradients(net: AECNet, batch: dict[str, np.ndarray], precision: str = "fp32"
                      ) -> tuple[np.ndarray, dict[str, float]]:
    """The gradient of all losses (both pathways' reconstruction losses, the three
    critics' Huber losses) w.r.t. the net's parameters, as one float32 vector in the
    net's layout order, and the loss values (`losses/...`).

    batch: magno (B, 2, 12, 32, 32) uint8, actions (B, 3) int64, rewards (B, 3) float32."""
    b = batch["magno"].shape[0]
    rows = pixel_patches(torch.from_numpy(batch["magno"]), COMPUTE_DTYPE[resolve_precision(precision)])
    grads: dict[str, list[torch.Tensor]] = {}
    codes: dict[str, list[torch.Tensor]] = {p: [] for p in PATHWAYS}
    metrics: dict[str, float] = {}
    for pathway in PATHWAYS:
        for s, scale in enumerate(SCALES):
            name = f"{pathway}_{scale}"
            # the pathway loss is the mean of its two scales: each scale's MSE weighs 1/2
            mse, code, grads[name] = autoencoder_gradients(net.ae[name], _patches(rows, pathway, s), 0.5)
            codes[pathway].append(code.float().reshape(b, GRID * GRID, -1))
            metrics[f"losses/ae_{name}"] = float(mse)
        metrics[f"losses/ae_{pathway}"] = (metrics[f"losses/ae_{pathway}_fine"]
                                           + metrics[f"losses/ae_{pathway}_coarse"]) / 2
    actions = torch.from_numpy(batch["actions"])
    rewards = torch.from_numpy(batch["rewards"])
    critic_loss = []
    for i, (joint, q) in enumerate(q_values(net, codes).items()):
        taken = q.gather(1, actions[:, i:i + 1]).squeeze(1)
        loss = F.huber_loss(taken, rewards[:, i])  # gamma = 0: the target is the reward
        critic_loss.append(loss)
        metrics[f"losses/critic_{joint}"] = float(loss.detach())
    critic_params = list(net.critic.parameters())
    critic_grads = torch.autograd.grad(sum(critic_loss), critic_params)
    flat = torch.cat([g.reshape(-1) for name in net.ae for g in grads[name]]
                     + [g.reshape(-1) for g in critic_grads])
    return flat.numpy(), metrics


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

"""Losses and gradients of one update (SPEC §6-§7), pure torch.

`compute_gradients` and `Adam.step` (optimiser.py) are the two halves of one update, split
so the same code runs in a simulator worker (gradients), a parameter server (Adam), a
single-process trainer (both) or a test.

The gradients come two ways: torch autograd through the networks' own forward
(`whole_loss`: any network networks.py defines), or the fused GEMM kernel (fused.py) that
computes SPEC §6's autoencoder only, and faster on a CPU; `resolve_update_impl` says which
one a net gets (docs/custom_networks.md).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from aec_dist.learner.fused import FUSED_PARAMETERS, _folded, _GradientSums, resolve_update_impl
from aec_dist.learner.networks import CRITIC_PATHWAY, GRID, PATHWAYS, SCALES, AECNet
from aec_dist.learner.patches import CHUNK, PATCH_COLUMNS, PIXEL, pathway_columns, pixel_patches
from aec_dist.learner.precision import COMPUTE_DTYPE, resolve_precision
from aec_dist.sim.head import JOINTS


@torch.no_grad()
def autoencode(net: AECNet, magno: torch.Tensor | np.ndarray,
               impl: str = "auto") -> tuple[dict[str, list[torch.Tensor]], dict[str, torch.Tensor]]:
    """For acting (always fp32: the reward is a small difference of two losses).
    magno: (B, 2 scales, 12, 32, 32) uint8 -> codes per pathway (one per scale, (B, 49,
    code)) and each sample's reconstruction loss per pathway_scale, (B,). impl as
    `resolve_update_impl`: the fused kernel's forward, or the net's own (any network)."""
    rows = pixel_patches(magno).to(torch.float32)
    b = rows.shape[1]
    codes: dict[str, list[torch.Tensor]] = {p: [] for p in PATHWAYS}
    recon_loss: dict[str, torch.Tensor] = {}
    if resolve_update_impl(impl, net) == "autograd":
        x = rows / PIXEL - 1  # the networks' [-1, 1] units
        for s, scale in enumerate(SCALES):
            for pathway in PATHWAYS:
                p = pathway_columns(x[s], pathway)
                code, recon = net.ae[f"{pathway}_{scale}"](p)
                codes[pathway].append(code)
                recon_loss[f"{pathway}_{scale}"] = (recon - p).square().mean(dim=(1, 2))
        return codes, recon_loss
    folded = _folded(net)
    for s, scale in enumerate(SCALES):
        x = rows[s].view(b * GRID * GRID, PATCH_COLUMNS)
        for pathway in PATHWAYS:
            f = folded[f"{pathway}_{scale}"]
            a2o, err = f.forward(pathway_columns(x, pathway))
            codes[pathway].append(a2o[:, :f.code].reshape(b, GRID * GRID, f.code))
            recon_loss[f"{pathway}_{scale}"] = err.reshape(b, -1).square().mean(dim=1) / PIXEL**2
    return codes, recon_loss


def pathway_loss(recon_loss: dict, pathway: str):
    """l of SPEC §6: the mean over the pathway's two scales (tensors, or the floats logged)."""
    return (recon_loss[f"{pathway}_fine"] + recon_loss[f"{pathway}_coarse"]) / 2


def q_values(net: AECNet, codes: dict[str, list[torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Each joint's Q-values (B, 9); the critics read the codes with the gradient stopped."""
    return {j: net.critic[j]([c.detach() for c in codes[CRITIC_PATHWAY[j]]]) for j in JOINTS}


def _batch_tensors(net: AECNet, batch: dict[str, np.ndarray],
                   precision: str) -> tuple[torch.dtype, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """A batch on the net's device: the compute dtype, patches (2, B, 49, 768) uint8,
    actions, rewards, and each transition's draw count as float (None where each was
    drawn once: the plain means then)."""
    device = next(net.parameters()).device
    dtype = COMPUTE_DTYPE[resolve_precision(precision, device.type)]
    patches = batch.get("patches")
    patches = pixel_patches(batch["magno"]) if patches is None else torch.as_tensor(patches)
    counts = batch.get("counts")
    # a copy: counts may be a read-only array from Ray's object store (torch warns on those)
    counts = None if counts is None else torch.tensor(np.asarray(counts), device=device)
    draws = counts.float() if counts is not None and bool((counts != 1).any()) else None
    return (dtype, patches.to(device), torch.as_tensor(batch["actions"], device=device),
            torch.as_tensor(batch["rewards"], device=device), draws)


def critic_losses(net: AECNet, codes: dict[str, list[torch.Tensor]], actions: torch.Tensor, rewards: torch.Tensor,
                  draws: torch.Tensor | None, huber_delta: float, bf16: bool) -> dict[str, torch.Tensor]:
    """Each joint's Huber loss of Q(s, a) against the reward (gamma = 0: the target is the
    reward itself), a mean over the draws. The critics' products in bf16 under bf16
    (autocast casts their weights), the Huber loss in fp32."""
    with torch.autocast(actions.device.type, dtype=torch.bfloat16, enabled=bf16):
        q_by_joint = q_values(net, codes)
    losses = {}
    for i, (joint, q) in enumerate(q_by_joint.items()):
        taken = q.float().gather(1, actions[:, i:i + 1]).squeeze(1)
        if draws is None:
            losses[joint] = F.huber_loss(taken, rewards[:, i], delta=huber_delta)
        else:
            losses[joint] = (F.huber_loss(taken, rewards[:, i], reduction="none", delta=huber_delta) * draws).sum() / draws.sum()
    return losses


def whole_loss(net: AECNet, patches: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
               draws: torch.Tensor | None, huber_delta: float, bf16: bool) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """All of SPEC §6-§7's losses through the networks' own forward, for autograd: both
    pathways' l (the mean of its two scales' MSEs, in [-1, 1] units; a transition drawn n
    times weighs n) and the critics' Huber losses. Tensors in, tensors out (no host
    sync), so torch.compile can take it whole. Returns the sum and its parts by metric name."""
    recon: dict[str, torch.Tensor] = {}
    codes: dict[str, list[torch.Tensor]] = {p: [] for p in PATHWAYS}
    for s, scale in enumerate(SCALES):
        x = patches[s].float() / PIXEL - 1  # (B, 49, 768)
        for pathway in PATHWAYS:
            p = pathway_columns(x, pathway)
            with torch.autocast(patches.device.type, dtype=torch.bfloat16, enabled=bf16):
                code, reconstruction = net.ae[f"{pathway}_{scale}"](p)
            per_sample = (reconstruction.float() - p).square().mean(dim=(1, 2))
            recon[f"{pathway}_{scale}"] = per_sample.mean() if draws is None else (per_sample * draws).sum() / draws.sum()
            codes[pathway].append(code)
    parts: dict[str, torch.Tensor] = {}
    for pathway in PATHWAYS:
        parts.update({f"ae_{pathway}_{scale}": recon[f"{pathway}_{scale}"] for scale in SCALES})
        parts[f"ae_{pathway}"] = pathway_loss(recon, pathway)
    critic = critic_losses(net, codes, actions, rewards, draws, huber_delta, bf16)
    parts.update({f"critic_{joint}": loss for joint, loss in critic.items()})
    total = sum(parts[f"ae_{pathway}"] for pathway in PATHWAYS) + sum(critic.values())
    return total, {name: value.detach() for name, value in parts.items()}


def _norm(tensors: list[torch.Tensor]) -> float:
    return float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in tensors])))


def _clipped_flat(net: AECNet, grad_of: dict[nn.Parameter, torch.Tensor], critic_clip: float,
                  metrics: dict[str, float]) -> np.ndarray:
    """Each critic's gradient clipped to the norm critic_clip (it comes from its own loss
    only: norms and clipping per joint), the norms into metrics, and the gradient as one
    vector in `net.parameters()` order, on the CPU."""
    for joint in JOINTS:
        params = list(net.critic[joint].parameters())
        norm = metrics[f"grads/critic_{joint}_norm"] = _norm([grad_of[p] for p in params])
        if critic_clip > 0 and norm > critic_clip:
            grad_of.update({p: grad_of[p] * (critic_clip / norm) for p in params})
    for pathway in PATHWAYS:
        metrics[f"grads/ae_{pathway}_norm"] = _norm([grad_of[p] for scale in SCALES
                                                     for p in net.ae[f"{pathway}_{scale}"].parameters()])
    return torch.cat([grad_of[p].reshape(-1) for p in net.parameters()]).cpu().numpy()


def compute_gradients(net: AECNet, batch: dict[str, np.ndarray], precision: str = "fp32", *, huber_delta: float = 1.0,
                      critic_clip: float = 0.0, impl: str = "auto") -> tuple[np.ndarray, dict[str, float]]:
    """The gradient of all losses (both pathways' reconstruction losses, the three
    critics' Huber losses) w.r.t. the net's parameters, as one float32 vector in the
    net's layout order, and the loss values (`losses/...`).

    batch: magno (B, 2, 12, 32, 32) uint8, actions (B, 3) int64, rewards (B, 3) float32;
    optionally patches (2, B, 49, 768) uint8 (`pixel_patches` of magno, which the replay
    buffer keeps: then they are not cut again) and counts (B,) int: how often each
    transition was drawn (the buffer draws with replacement and sends each distinct one
    once: the losses are the means over all draws, computed on ~9 % fewer rows).

    impl (`resolve_update_impl`): "fused", the hand-written kernel (SPEC §6's network
    only); "autograd", `autograd_gradients` (any network); "auto", fused where it applies.

    It runs on the net's device (a learner's GPU: its patches go there as uint8, 15 MB
    for 200 samples); the gradient comes back to the CPU."""
    if resolve_update_impl(impl, net) == "autograd":
        return autograd_gradients(net, batch, precision, huber_delta=huber_delta, critic_clip=critic_clip)
    dtype, patches, actions, rewards, draws = _batch_tensors(net, batch, precision)
    b = patches.shape[1]
    row_weight = None if draws is None else draws.to(dtype).repeat_interleave(GRID * GRID)[:, None]
    sums = {name: _GradientSums(ae, dtype) for name, ae in net.ae.items()}
    code_chunks: dict[str, list[torch.Tensor]] = {name: [] for name in net.ae}
    for start in range(0, b, CHUNK):
        weight = None if row_weight is None else row_weight[start * GRID * GRID:(start + CHUNK) * GRID * GRID]
        for s, scale in enumerate(SCALES):
            x = patches[s, start:start + CHUNK].to(dtype).view(-1, PATCH_COLUMNS)
            for pathway in PATHWAYS:
                name = f"{pathway}_{scale}"
                code_chunks[name].append(sums[name].add(pathway_columns(x, pathway), weight))
    grad_of: dict[nn.Parameter, torch.Tensor] = {}
    codes: dict[str, list[torch.Tensor]] = {p: [] for p in PATHWAYS}
    metrics: dict[str, float] = {}
    for pathway in PATHWAYS:
        for scale in SCALES:
            name = f"{pathway}_{scale}"
            # the pathway loss is the mean of its two scales: each scale's MSE weighs 1/2
            metrics[f"losses/ae_{name}"], grads = sums[name].result(0.5)
            # by name: a parameter the kernel does not know has no gradient, and the flat vector fails loudly
            grad_of.update(zip((net.ae[name].get_parameter(n) for n in FUSED_PARAMETERS), grads))
            codes[pathway].append(torch.cat(code_chunks[name]).reshape(b, GRID * GRID, -1))
        metrics[f"losses/ae_{pathway}"] = pathway_loss(
            {f"{pathway}_{scale}": metrics[f"losses/ae_{pathway}_{scale}"] for scale in SCALES}, pathway)
    # the critics' products in the compute dtype too (the codes already are)
    critic = critic_losses(net, codes, actions, rewards, draws, huber_delta, dtype == torch.bfloat16)
    metrics.update({f"losses/critic_{joint}": float(loss.detach()) for joint, loss in critic.items()})
    critic_params = list(net.critic.parameters())
    grad_of.update(zip(critic_params, torch.autograd.grad(sum(critic.values()), critic_params)))
    return _clipped_flat(net, grad_of, critic_clip, metrics), metrics


def autograd_gradients(net: AECNet, batch: dict[str, np.ndarray], precision: str = "fp32", *, huber_delta: float = 1.0,
                       critic_clip: float = 0.0, loss=whole_loss) -> tuple[np.ndarray, dict[str, float]]:
    """compute_gradients by torch autograd through the networks' own forward: any network
    networks.py defines. Under bf16 the networks run in torch.autocast(bfloat16); fp32
    is plain fp32. loss: `whole_loss`, or a torch.compile of it (benchmarks/update_impl.py)."""
    dtype, patches, actions, rewards, draws = _batch_tensors(net, batch, precision)
    total, parts = loss(net, patches, actions, rewards, draws, huber_delta, dtype == torch.bfloat16)
    params = list(net.parameters())
    grad_of = dict(zip(params, torch.autograd.grad(total, params)))
    metrics = {f"losses/{name}": float(value) for name, value in parts.items()}
    return _clipped_flat(net, grad_of, critic_clip, metrics), metrics

"""Losses, gradients and the Adam step (SPEC §6-§7), pure torch.

`compute_gradients` and `Adam.step` are the two halves of one update, split so the
same code runs in a simulator worker (gradients), a parameter server (Adam), a
single-process trainer (both) or a test.

The gradients come two ways: torch autograd through the networks' own forward
(`whole_loss`: any network networks.py defines), or a hand-written fused GEMM kernel
(`_GradientSums`) that computes SPEC §6's autoencoder only, and faster on a CPU;
`resolve_update_impl` says which one a net gets (docs/custom_networks.md).
"""

from __future__ import annotations

import functools
import math
import os
import warnings
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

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


NATIVE_BF16_ENV = "AEC_NATIVE_BF16"
"""Set to 0 to make `--precision auto` act as on a CPU without native bf16 (fp32), on any
machine: how CI tests that branch on a CPU that has it. 1 insists on native bf16 and is
refused where the CPU has none (bf16 would be emulated, ~70x slower than fp32)."""


class PrecisionError(ValueError):
    """AEC_NATIVE_BF16 asks for what this CPU cannot do, or is not 0 or 1."""


@functools.cache
def cpu_has_native_bf16() -> bool:
    """The CPU's own answer: bf16 products in hardware (AMX or AVX512-BF16)."""
    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:  # a torch without these probes: stay safe
        return False


def native_bf16() -> bool:
    """Whether `--precision auto` treats this CPU as having native bf16: the CPU's answer,
    unless AEC_NATIVE_BF16 overrides it (the one place the variable is read)."""
    value = os.environ.get(NATIVE_BF16_ENV, "").strip()
    if value == "":
        return cpu_has_native_bf16()
    if value == "0":
        return False
    if value == "1":
        if not cpu_has_native_bf16():
            raise PrecisionError(f"{NATIVE_BF16_ENV}=1, but this CPU has no native bf16 (no AMX, no AVX512-BF16): "
                                 f"bf16 would be emulated and far slower than fp32; unset it (auto then gives fp32)")
        return True
    raise PrecisionError(f"{NATIVE_BF16_ENV} must be 0 or 1 (or unset), got {value!r}")


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """"auto" -> "bf16" on a CPU with native bf16 products (AMX or AVX512-BF16: there the
    update is ~2x faster and learns the same, experiments/results/learning), else "fp32"
    (emulated bf16 is slower than fp32); on a CUDA device, "bf16" where it has bf16."""
    if precision != "auto":
        return precision
    if device == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if native_bf16() else "fp32"


PIXEL = 127.5
"""Patches enter the networks as raw pixel values x (0..255, exact in bf16); the input
p = x / 127.5 - 1 is folded into the first layer's weights and the target into the
decoder's, so no pass over a patch matrix is spent on scaling."""
PATCH_COLUMNS = 12 * PATCH * PATCH
PARVO_COLUMNS = slice(6 * PATCH * PATCH, 12 * PATCH * PATCH)
"""The parvo input [L_t, R_t] is magno channels 6..11: these columns of a magno patch row
(a strided view, no copy)."""
CHUNK = 40
"""Samples per pass of the update (40 x 49 = 1960 patch rows): each layer's activations
of a chunk stay in the core's L2 cache between the GEMMs that read them, and no pass
allocates (and page-faults) tens of MB."""


def pixel_patches(magno: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(B, 2 scales, 12, 32, 32) uint8 -> (2 scales, B, 49, 768) uint8: each sample's
    magno patches, one row per 8x8 patch of the 7x7 grid, flattened as (channel, y, x).
    The replay buffer keeps its transitions in this form too (see ReplayBuffer)."""
    if isinstance(magno, np.ndarray) and not magno.flags.writeable:
        magno = magno.copy()  # e.g. a mirror from Ray's object store: torch warns on read-only arrays
    m = torch.as_tensor(magno)
    b = m.shape[0]
    u = m.unfold(3, PATCH, STRIDE).unfold(4, PATCH, STRIDE)  # (B, 2, 12, 7, 7, 8, 8)
    return u.permute(1, 0, 3, 4, 2, 5, 6).reshape(2, b, GRID * GRID, PATCH_COLUMNS)


def _columns(rows: torch.Tensor, pathway: str) -> torch.Tensor:
    return rows if pathway == "magno" else rows[..., PARVO_COLUMNS]


UPDATE_IMPLS = ("auto", "fused", "autograd")
FUSED_LAYERS = (("enc1", nn.Linear), ("enc2", nn.Linear), ("dec", nn.Linear), ("act", nn.LeakyReLU))
FUSED_PARAMETERS = ("enc1.weight", "enc1.bias", "enc2.weight", "enc2.bias", "dec.weight", "dec.bias")
"""The one autoencoder the fused kernel computes (SPEC §6), and the parameters whose
gradients `_GradientSums.result` returns, in its order."""


def _fused_mismatch(net: AECNet) -> str | None:
    """Why the fused kernel cannot compute this net's autoencoders, or None where it can.
    Read off the modules (cheap: it runs at every look), so a change to
    PatchAutoencoder.forward alone is not seen."""
    for name, ae in net.ae.items():
        if type(ae) is not PatchAutoencoder:
            return f"ae.{name} is a {type(ae).__name__}, not a PatchAutoencoder"
        layers = tuple((n, type(m)) for n, m in ae.named_children())
        if layers != FUSED_LAYERS:
            return f"ae.{name} has the layers {[(n, t.__name__) for n, t in layers]}"
        if ae.act.negative_slope != SLOPE:
            return f"ae.{name}'s LeakyReLU has slope {ae.act.negative_slope}, not {SLOPE}"
        if any(layer.bias is None for layer in (ae.enc1, ae.enc2, ae.dec)):
            return f"ae.{name} has a Linear layer without bias"
    return None


def supports_fused(net: AECNet) -> bool:
    """Whether the fused kernel computes this net: every autoencoder a PatchAutoencoder of
    exactly enc1 -> enc2 -> dec Linear layers (with biases), LeakyReLU(0.2) after the
    first two. The critics are any: both ways train them by autograd."""
    return _fused_mismatch(net) is None


def resolve_update_impl(impl: str, net: AECNet) -> str:
    """"auto" -> "fused" where `supports_fused(net)`, else "autograd"; "fused" on a net it
    does not compute is refused (ValueError, saying why) rather than silently wrong."""
    if impl not in UPDATE_IMPLS:
        raise ValueError(f"the update implementation must be one of {UPDATE_IMPLS}, got {impl!r}")
    if impl == "autograd":
        return impl
    mismatch = _fused_mismatch(net)
    if mismatch and impl == "fused":
        raise ValueError(f"the fused update kernel computes only SPEC §6's autoencoder (enc1 -> enc2 -> dec Linear, "
                         f"LeakyReLU({SLOPE}) after the first two), and {mismatch}: use --update-impl autograd "
                         f"(or auto)")
    return "autograd" if mismatch else "fused"


def _leaky_backward(grad: torch.Tensor, activation: torch.Tensor) -> torch.Tensor:
    """grad * LeakyReLU'(z), read off the activation (its sign is z's)."""
    return torch.ops.aten.leaky_relu_backward(grad, activation, SLOPE, True)


class FoldedAutoencoder:
    """One patch autoencoder's weights arranged for GEMMs on pixel patches x (N, K), in a
    compute dtype (fp32 or bf16; the GEMMs accumulate in fp32 either way). Only for the
    layout `supports_fused` accepts.

    - layer 1: z1 = (w1 / 127.5) x + (b1 - w1 1), the input scaling folded in;
    - layer 2 has one extra output fixed at 1 (zero weights, bias 1; LeakyReLU(1) = 1): the
      codes come out as [a2 | 1], so the decoder's bias and its gradient ride on GEMMs;
    - decoder: err = x - 127.5 (w3 a2 + b3 + 1) = x - [a2 | 1] W3o^T, one GEMM with x as
      its C operand: err is -127.5 (reconstruction - p), p in the networks' [-1, 1] units."""

    def __init__(self, ae: PatchAutoencoder, dtype: torch.dtype):
        w1, b1 = ae.enc1.weight.detach(), ae.enc1.bias.detach()
        w2, b2 = ae.enc2.weight.detach(), ae.enc2.bias.detach()
        w3, b3 = ae.dec.weight.detach(), ae.dec.bias.detach()
        code, hidden = w2.shape
        self.code = code
        self.w1t = (w1 / PIXEL).t().to(dtype)
        self.b1 = (b1 - w1.sum(1)).to(dtype)
        w2o = torch.cat([w2, w2.new_zeros(1, hidden)])  # (code + 1, hidden)
        self.w2o = w2o.to(dtype)  # for the backward
        self.w2ot = w2o.t().to(dtype)
        self.b2o = torch.cat([b2, b2.new_ones(1)]).to(dtype)
        self.neg_w3ot = torch.cat([w3, (b3 + 1)[:, None]], dim=1).mul_(-PIXEL).t().contiguous().to(dtype)
        self.w3o = torch.cat([w3, w3.new_zeros(w3.shape[0], 1)], dim=1).to(dtype)  # (K, code + 1), backward

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (N, K) pixel patches -> [codes | 1] (N, code + 1), err (N, K)."""
        a1 = F.leaky_relu_(torch.addmm(self.b1, x, self.w1t), SLOPE)
        a2o = F.leaky_relu_(torch.addmm(self.b2o, a1, self.w2ot), SLOPE)
        return a2o, torch.addmm(x, a2o, self.neg_w3ot)


class _GradientSums:
    """One autoencoder's backward over chunks: unscaled sums, scaled once at the end.
    (Keeping the hidden layer transposed, so that every GEMM's first operand is contiguous,
    was faster alone and not within a whole update: not kept.)"""

    def __init__(self, ae: PatchAutoencoder, dtype: torch.dtype):
        self.folded = FoldedAutoencoder(ae, dtype)
        hidden, k = ae.enc1.weight.shape
        zeros = functools.partial(torch.zeros, device=ae.enc1.weight.device)  # the net's device
        self.g1 = zeros(hidden, k)
        self.s1 = zeros(hidden)
        self.g2 = zeros(self.folded.code + 1, hidden)
        self.s2 = zeros(self.folded.code + 1)
        self.g3 = zeros(self.folded.code + 1, k)
        self.squares = zeros((), dtype=torch.float64)
        self.elements = 0

    def add(self, x: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
        """Forward and backward of one chunk x (N, K), each row counted `weight` (N, 1)
        times (default once); returns the chunk's codes (N, code). Every gradient is
        linear in err, so weighting the two small matrices err meets (the codes for the
        decoder's gradient, the code-layer deltas) weights it all."""
        f = self.folded
        a1 = F.leaky_relu_(torch.addmm(f.b1, x, f.w1t), SLOPE)
        a2o = F.leaky_relu_(torch.addmm(f.b2o, a1, f.w2ot), SLOPE)
        err = torch.addmm(x, a2o, f.neg_w3ot)
        # (the bf16 sum of squares is ~0.3 % off: reporting only)
        squares = torch.linalg.vector_norm(err, dim=1).double().square()
        if weight is None:
            self.squares += squares.sum()
            self.elements += err.numel()
            self.g3 += torch.mm(a2o.t(), err)  # [dw3^T; db3] up to the scale
            d = _leaky_backward(torch.mm(err, f.w3o), a2o)  # its last column is 0 (w3o's zero column)
        else:
            self.squares += (squares * weight[:, 0].double()).sum()
            self.elements += float(weight.sum()) * err.shape[1]
            self.g3 += torch.mm((a2o * weight).t(), err)
            d = _leaky_backward(torch.mm(err, f.w3o), a2o).mul_(weight)
        self.g2 += torch.mm(d.t(), a1)
        self.s2 += d.sum(0)
        d = _leaky_backward(torch.mm(d, f.w2o), a1)
        self.g1 += torch.mm(d.t(), x)
        self.s1 += d.sum(0)
        return a2o[:, :f.code]

    def result(self, weight: float) -> tuple[float, list[torch.Tensor]]:
        """The MSE (in [-1, 1] units, as SPEC §6) and the gradients of weight * MSE w.r.t.
        (enc1.weight, enc1.bias, enc2.weight, enc2.bias, dec.weight, dec.bias), fp32."""
        mse = float(self.squares) / (PIXEL**2 * self.elements)
        # d(weight * MSE)/d(reconstruction in [-1, 1] units) = scale * 127.5 (r - p) = -scale * err
        scale = -2.0 * weight / (PIXEL * self.elements)
        c = self.folded.code
        g_b1 = self.s1 * scale
        # dz1^T p = dz1^T x / 127.5 - (dz1^T 1) 1^T
        g_w1 = self.g1.mul_(scale / PIXEL).sub_(g_b1[:, None])
        return mse, [g_w1, g_b1, self.g2[:c] * scale, self.s2[:c] * scale,
                     self.g3[:c].t() * scale, self.g3[c] * scale]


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
                p = _columns(x[s], pathway)
                code, recon = net.ae[f"{pathway}_{scale}"](p)
                codes[pathway].append(code)
                recon_loss[f"{pathway}_{scale}"] = (recon - p).square().mean(dim=(1, 2))
        return codes, recon_loss
    folded = _folded(net)
    for s, scale in enumerate(SCALES):
        x = rows[s].view(b * GRID * GRID, PATCH_COLUMNS)
        for pathway in PATHWAYS:
            f = folded[f"{pathway}_{scale}"]
            a2o, err = f.forward(_columns(x, pathway))
            codes[pathway].append(a2o[:, :f.code].reshape(b, GRID * GRID, f.code))
            recon_loss[f"{pathway}_{scale}"] = err.reshape(b, -1).square().mean(dim=1) / PIXEL**2
    return codes, recon_loss


def _folded(net: AECNet) -> dict[str, FoldedAutoencoder]:
    """The acting weights in fp32, folded once per weight change (tensor versions count
    every in-place change, whoever makes it)."""
    params = net.__dict__.get("_ae_parameters")
    if params is None:
        params = net.__dict__["_ae_parameters"] = list(net.ae.parameters())
    key = tuple((id(p), p._version) for p in params)
    cache = net.__dict__.get("_folded_cache")
    if cache is None or cache[0] != key:
        cache = (key, {name: FoldedAutoencoder(ae, torch.float32) for name, ae in net.ae.items()})
        net.__dict__["_folded_cache"] = cache
    return cache[1]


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
            p = _columns(x, pathway)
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
                code_chunks[name].append(sums[name].add(_columns(x, pathway), weight))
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

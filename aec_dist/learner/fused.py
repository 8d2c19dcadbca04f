"""The fused GEMM kernel of SPEC §6's patch autoencoder (forward and backward by hand, on
pixel patches with the input scaling folded into the weights; fp32 or bf16), and which
networks it computes (`resolve_update_impl`; any other network trains by autograd:
docs/custom_networks.md)."""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F
from torch import nn

from aec_dist.learner.networks import SLOPE, AECNet, PatchAutoencoder
from aec_dist.learner.patches import PIXEL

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

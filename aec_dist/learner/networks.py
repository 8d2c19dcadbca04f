"""The networks of SPEC §6: four patch-wise autoencoders and three critics (pure torch).

A patch-wise autoencoder is a conv 8x8 stride 4 followed by 1x1 convs: the same small
fully-connected network applied to each 8x8 patch of a 7x7 grid. It is written here as
exactly that, Linear layers on the patch matrix (one GEMM per layer for the whole
batch), which is the same function as the convs (tested) and faster on a CPU.

This file is the one definition of the networks: `update.py` trains whatever they are
by autograd on their forward, and its hand-written fused kernel only where
`update.supports_fused` recognises the SPEC autoencoder's modules (docs/custom_networks.md).

All parameters live in one flat float32 vector in a fixed order (autoencoders first,
then critics), so weights and gradients move between processes as one array.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

PATCH, STRIDE, GRID = 8, 4, 7
SLOPE = 0.2
PATHWAYS = ("parvo", "magno")
SCALES = ("fine", "coarse")
CHANNELS = {"parvo": 6, "magno": 12}
HIDDEN = {"parvo": 96, "magno": 192}
CODE = {"parvo": 24, "magno": 48}
CRITIC_PATHWAY = {"pan": "magno", "tilt": "magno", "vergence": "parvo"}
CRITIC_FILTERS = {"pan": 64, "tilt": 64, "vergence": 32}
N_ACTIONS = 9


class PatchAutoencoder(nn.Module):
    """Encoder: 8x8xC -> hidden -> code (LeakyReLU); decoder: code -> 8x8xC (linear).
    The activation is a module, so the fused kernel can see which one it is."""

    def __init__(self, channels: int, hidden: int, code: int):
        super().__init__()
        k = channels * PATCH * PATCH
        self.enc1 = nn.Linear(k, hidden)  # = conv hidden filters 8x8 stride 4
        self.enc2 = nn.Linear(hidden, code)  # = conv code filters 1x1
        self.dec = nn.Linear(code, k)  # = conv 8*8*C filters 1x1, linear
        self.act = nn.LeakyReLU(SLOPE)

    def forward(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """p: (..., C*64) patches in [-1, 1] units (pixel / 127.5 - 1) -> (code (..., code),
        reconstruction (..., C*64) in the same units)."""
        code = self.act(self.enc2(self.act(self.enc1(p))))
        return code, self.dec(code)


def spec_autoencoder(pathway: str) -> PatchAutoencoder:
    """SPEC §6's autoencoder of a pathway (either scale)."""
    return PatchAutoencoder(CHANNELS[pathway], HIDDEN[pathway], CODE[pathway])


class Critic(nn.Module):
    """Per scale: conv 2x2 -> max-pool 2x2 -> flatten; both scales -> FC 200 -> FC 9."""

    def __init__(self, code: int, filters: int):
        super().__init__()
        self.conv = nn.ModuleList([nn.Conv2d(code, filters, 2) for _ in SCALES])
        self.fc1 = nn.Linear(len(SCALES) * filters * 3 * 3, 200)
        self.fc2 = nn.Linear(200, N_ACTIONS)

    def forward(self, codes: list[torch.Tensor]) -> torch.Tensor:
        """codes: per scale (B, 49, code) -> Q-values (B, 9)."""
        flat = []
        for conv, c in zip(self.conv, codes):
            grid = c.reshape(c.shape[0], GRID, GRID, -1).permute(0, 3, 1, 2)  # (B, code, 7, 7)
            # pool, then LeakyReLU: the same numbers (it is increasing) on a quarter of the elements
            flat.append(F.leaky_relu(F.max_pool2d(conv(grid), 2), SLOPE).flatten(1))
        return self.fc2(F.leaky_relu(self.fc1(torch.cat(flat, dim=1)), SLOPE))


class AECNet(nn.Module):
    """Autoencoders `ae[pathway_scale]` and critics `critic[joint]`.

    autoencoder: builds one scale's autoencoder of a pathway: a module whose forward maps
    (..., C*64) patches in [-1, 1] units to (codes (..., CODE[pathway]), reconstruction),
    as PatchAutoencoder.forward does (the critics read CODE[pathway] features)."""

    def __init__(self, autoencoder: Callable[[str], nn.Module] = spec_autoencoder):
        super().__init__()
        self.ae = nn.ModuleDict({f"{p}_{s}": autoencoder(p) for p in PATHWAYS for s in SCALES})
        self.critic = nn.ModuleDict({j: Critic(CODE[CRITIC_PATHWAY[j]], CRITIC_FILTERS[j])
                                     for j in ("pan", "tilt", "vergence")})
        self.layout = [(name, tuple(p.shape)) for name, p in self.named_parameters()]
        self.sizes = [p.numel() for p in self.parameters()]  # the flat vector's tensors, in order
        self.n_params = sum(self.sizes)
        self.n_ae_params = sum(p.numel() for p in self.ae.parameters())

    def get_flat(self) -> np.ndarray:
        return torch.nn.utils.parameters_to_vector(self.parameters()).detach().numpy().copy()

    def set_flat(self, flat: np.ndarray) -> None:
        if flat.shape != (self.n_params,) or flat.dtype != np.float32:
            raise ValueError(f"weights must be float32 of shape ({self.n_params},), got {flat.dtype} {flat.shape}")
        with warnings.catch_warnings():  # a read-only array (Ray's zero-copy) is only read here
            warnings.simplefilter("ignore", UserWarning)
            source = torch.from_numpy(flat)
        offset = 0
        with torch.no_grad():  # in place: parameters own their storage, and their versions count the change
            for p in self.parameters():
                p.copy_(source[offset:offset + p.numel()].view_as(p))
                offset += p.numel()


@dataclass
class Weights:
    """All parameters as one float32 vector, and the version that produced them."""

    version: int
    flat: np.ndarray


class DeeperAutoencoder(PatchAutoencoder):
    """SPEC §6's autoencoder with a second hidden layer (hidden -> hidden, LeakyReLU): a second
    network to choose by --network (docs/custom_networks.md); the fused kernel does not compute
    it, autograd does."""

    def __init__(self, pathway: str):
        super().__init__(CHANNELS[pathway], HIDDEN[pathway], CODE[pathway])
        self.enc_more = nn.Linear(HIDDEN[pathway], HIDDEN[pathway])  # registered last: its parameters come after dec's

    def forward(self, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        code = self.act(self.enc2(self.act(self.enc_more(self.act(self.enc1(p))))))
        return code, self.dec(code)


NETWORKS: dict[str, Callable[[str], nn.Module]] = {"spec": spec_autoencoder, "deeper": DeeperAutoencoder}
"""--network: each name's autoencoder builder (pathway -> module), the critics being SPEC §6's.
A user's network is one more entry here (docs/custom_networks.md)."""


def make_network(name: str = "spec") -> AECNet:
    """The network --network names (ValueError for a name NETWORKS does not hold)."""
    if name not in NETWORKS:
        raise ValueError(f"network must be one of {', '.join(NETWORKS)} (learner/networks.py NETWORKS), got {name!r}")
    return AECNet(autoencoder=NETWORKS[name])


def init_weights(seed: int, network: str = "spec") -> tuple[AECNet, Weights]:
    torch.manual_seed(seed)
    net = make_network(network)
    return net, Weights(version=0, flat=net.get_flat())

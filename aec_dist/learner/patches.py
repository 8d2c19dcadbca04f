"""The autoencoders' input as pixel patches: one row per 8x8 patch of the 7x7 grid, as raw
uint8 pixel values (the replay buffer keeps transitions so; the update and acting read them)."""

from __future__ import annotations

import numpy as np
import torch

from aec_dist.learner.networks import GRID, PATCH, STRIDE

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


def pathway_columns(rows: torch.Tensor, pathway: str) -> torch.Tensor:
    """A pathway's columns of magno patch rows (parvo: the current frames' half)."""
    return rows if pathway == "magno" else rows[..., PARVO_COLUMNS]

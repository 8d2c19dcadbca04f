"""Measuring what the eyes see: sub-pixel image shifts (the geometry benchmark and tests measure the
simulator with them)."""

from __future__ import annotations

import itertools

import numpy as np
from scipy import ndimage


def gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) or (3, H, W) uint8 -> (H, W) float64 luminance."""
    if image.shape[0] == 3:
        image = image.transpose(1, 2, 0)
    return image.astype(np.float64) @ np.array([0.299, 0.587, 0.114])


def measure_shift(a: np.ndarray, b: np.ndarray, max_shift: int = 6, border: int = 7) -> np.ndarray:
    """The shift (rows down, columns right) in px with b(x) ~ a(x - shift).

    Integer search by sum of squared differences, then Gauss-Newton (Lucas-Kanade) on a
    cubic-spline shifted `a`, both on the interior (the border keeps shifted-in pixels
    out of the comparison).
    """
    a, b = gray(a), gray(b)
    inner = (slice(border, -border), slice(border, -border))

    def moved(s) -> np.ndarray:
        return ndimage.shift(a, s, order=3, mode="nearest")

    grid = itertools.product(range(-max_shift, max_shift + 1), repeat=2)
    shift = np.array(min(grid, key=lambda s: np.mean((moved(s)[inner] - b[inner]) ** 2)), dtype=float)
    for _ in range(30):
        m = moved(shift)
        g = np.stack([np.gradient(m, axis=0)[inner].ravel(), np.gradient(m, axis=1)[inner].ravel()], axis=1)
        residual = (b - m)[inner].ravel()
        # b ~ m - g . ds  =>  least squares for ds
        ds = -np.linalg.lstsq(g, residual, rcond=None)[0]
        shift += ds
        if np.abs(ds).max() < 1e-4:
            break
    return shift

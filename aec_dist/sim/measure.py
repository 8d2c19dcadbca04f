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
    out of the comparison). An integer shift of the interior is a slice of `a` (the spline
    interpolates: it is `a` itself at whole pixels): a call took 62 ms with spline shifts, 4.7 ms so.
    """
    if border <= max_shift:
        raise ValueError(f"border ({border}) must exceed max_shift ({max_shift})")
    a, b = gray(a), gray(b)
    inner = (slice(border, -border), slice(border, -border))
    rows, cols = a.shape

    def moved(s) -> np.ndarray:
        return ndimage.shift(a, s, order=3, mode="nearest")

    def moved_inner(s) -> np.ndarray:  # moved(s)[inner] for a whole-pixel s: a(x - s) on the interior
        return a[border - s[0]:rows - border - s[0], border - s[1]:cols - border - s[1]]

    grid = itertools.product(range(-max_shift, max_shift + 1), repeat=2)
    shift = np.array(min(grid, key=lambda s: np.mean((moved_inner(s) - b[inner]) ** 2)), dtype=float)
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

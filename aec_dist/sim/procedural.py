"""Procedural stimuli: textures with natural images' second-order statistics, a new one per
crop (unlimited variety, nothing to ship), and a test set of held-back seeds."""

from __future__ import annotations

import math

import numpy as np

from aec_dist.sim.stimuli import MIN_TEXTURE, TEXTURE_TRIES, texture_energy

PROCEDURAL_SIDE = 384
"""Side of a procedural texture in samples: above the ~356 samples make_texture keeps of the
screen (2 per eye pixel), so it is resampled down, never up."""
PROCEDURAL_TRAIN, PROCEDURAL_TEST = 1, 2
"""The first word of a procedural texture's seed: training textures [1, drawn], test ones [2, k],
so no training draw can give a test texture."""


class ProceduralSource:
    """Textures with natural images' second-order statistics: a 1/f^alpha amplitude spectrum
    (alpha in [0.8, 1.3], around natural images' ~1) with random phases, isotropic or (half of
    them) with their energy around one orientation; a luminance field and two weaker colour-
    opponent ones. Unlimited variety and nothing to ship."""

    names = ["procedural"]

    def __len__(self) -> int:
        return 1

    def random_crop(self, rng: np.random.Generator) -> tuple[np.ndarray, str]:
        best, best_energy, seed = None, -1.0, 0
        for _ in range(TEXTURE_TRIES):  # (1/f textures pass at once: the loop guards the odd blank one)
            seed = int(rng.integers(2**62))
            texture = procedural_texture(np.random.default_rng([PROCEDURAL_TRAIN, seed]))
            energy = texture_energy(texture)
            if energy >= MIN_TEXTURE:
                return texture, f"1/f#{seed:x}"
            if energy > best_energy:
                best, best_energy = texture, energy
        return best, f"1/f#{seed:x}"

    def test_crop(self, k: int) -> tuple[np.ndarray, str]:
        for attempt in range(TEXTURE_TRIES):
            texture = procedural_texture(np.random.default_rng([PROCEDURAL_TEST, k, attempt]))
            if texture_energy(texture) >= MIN_TEXTURE:
                break
        return texture, f"1/f-test{k}"


def procedural_texture(rng: np.random.Generator, side: int = PROCEDURAL_SIDE) -> np.ndarray:
    """One (side, side, 3) uint8 texture (ProceduralSource) from rng's draws."""
    fy, fx = np.fft.fftfreq(side)[:, None], np.fft.rfftfreq(side)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    amplitude = f ** -rng.uniform(0.8, 1.3)
    if rng.random() < 0.5:  # oriented: energy around one orientation, some everywhere
        theta = np.arctan2(fy, fx)
        d = np.angle(np.exp(2j * (theta - rng.uniform(0, math.pi)))) / 2  # orientation difference, mod pi
        amplitude = amplitude * (0.15 + np.exp(-0.5 * (d / rng.uniform(0.15, 0.5)) ** 2))
    amplitude[0, 0] = 0.0
    fields = []
    for _ in range(3):
        phase = np.exp(2j * math.pi * rng.random(amplitude.shape))
        field = np.fft.irfft2(amplitude * phase, s=(side, side))
        fields.append(field / field.std())
    lum, red_green, blue_yellow = fields
    chroma = rng.uniform(0.1, 0.4)  # natural images' colour contrast is a fraction of their luminance's
    rgb = np.stack([lum + chroma * (red_green + 0.5 * blue_yellow), lum - chroma * red_green,
                    lum - chroma * blue_yellow], axis=-1)
    contrast = rng.uniform(0.5, 1.0)  # +-2.5 sd spans this share of 0..255
    image = 127.5 + rgb * (127.5 * contrast / 2.5)
    return np.clip(image + rng.uniform(-20, 20), 0, 255).round().astype(np.uint8)

"""Perturbations of the simulated head (SPEC §10): the body or optics change from a given
episode on, the agent is not told, and the ground truth is measured against the true
(perturbed) geometry, so a head that has not recalibrated shows it in its test error.

A schedule is text, `EPISODE:field=value,field=value;EPISODE:...`, e.g.
`5000:vergence_gain=1.5,right_blur=1.0;8000:vergence_gain=1`: from each listed episode
count (the parameter server's, over all workers) the named fields take their values;
unnamed fields keep the values they had.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from aec_dist.sim.head import INTEROCULAR_M


class PerturbationError(ValueError):
    """A schedule that cannot be parsed or holds an out-of-range value."""


@dataclass(frozen=True)
class Perturbation:
    pan_gain: float = 1.0
    """An action of a px/iteration^2 accelerates pan by gain*a."""
    tilt_gain: float = 1.0
    """An action of a px/iteration^2 accelerates tilt by gain*a."""
    vergence_gain: float = 1.0
    """An action of a px moves vergence by gain*a."""
    pan_drift: float = 0.0
    """Added to every executed pan action (px/iteration^2, a constant push)."""
    tilt_drift: float = 0.0
    """Added to every executed tilt action (px/iteration^2)."""
    vergence_drift: float = 0.0
    """Added to every executed vergence movement (px per iteration)."""
    right_blur: float = 0.0
    """Gaussian blur of the right eye's image, sigma in px (0: sharp)."""
    right_contrast: float = 1.0
    """Contrast of the right eye's image about mid-grey (1: unchanged)."""
    right_red: float = 1.0
    """Gain of the right eye's red channel."""
    right_green: float = 1.0
    """Gain of the right eye's green channel."""
    right_blue: float = 1.0
    """Gain of the right eye's blue channel."""
    right_vertical_px: float = 0.0
    """The right camera turned up by this many px: a vertical disparity no joint can remove."""
    interocular_m: float = INTEROCULAR_M
    """Distance between the eyes' optical centres, metres (nominal 0.068)."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise PerturbationError(f"{f.name} must be a finite number, got {value!r}")
        for name in ("pan_gain", "tilt_gain", "vergence_gain"):
            if not 0.1 <= getattr(self, name) <= 10:
                raise PerturbationError(f"{name} must be in [0.1, 10], got {getattr(self, name)}")
        for name in ("pan_drift", "tilt_drift", "vergence_drift", "right_vertical_px"):
            if abs(getattr(self, name)) > 20:
                raise PerturbationError(f"{name} must be in [-20, 20] px, got {getattr(self, name)}")
        if not 0 <= self.right_blur <= 10:
            raise PerturbationError(f"right_blur must be in [0, 10] px, got {self.right_blur}")
        for name in ("right_contrast", "right_red", "right_green", "right_blue"):
            if not 0 <= getattr(self, name) <= 4:
                raise PerturbationError(f"{name} must be in [0, 4], got {getattr(self, name)}")
        if not 0.01 <= self.interocular_m <= 0.5:
            raise PerturbationError(f"interocular_m must be in [0.01, 0.5] m, got {self.interocular_m}")

    @property
    def gains(self) -> np.ndarray:
        return np.array([self.pan_gain, self.tilt_gain, self.vergence_gain])

    @property
    def drifts(self) -> np.ndarray:
        return np.array([self.pan_drift, self.tilt_drift, self.vergence_drift])

    def changes(self) -> dict[str, float]:
        """The fields that differ from the nominal head."""
        nominal = Perturbation()
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                if getattr(self, f.name) != getattr(nominal, f.name)}

    def text(self) -> str:
        return ",".join(f"{k}={v:g}" for k, v in self.changes().items()) or "none"

    def right_eye(self, image: np.ndarray) -> np.ndarray:
        """The right eye's optics applied to its rendered (H, W, 3) uint8 image."""
        gains = (self.right_red, self.right_green, self.right_blue)
        blur, contrast, colour = self.right_blur > 0, self.right_contrast != 1, gains != (1, 1, 1)
        if not (blur or contrast or colour):
            return image
        out = image.astype(np.float32)
        if blur:
            out = cv2.GaussianBlur(out, (0, 0), self.right_blur, borderType=cv2.BORDER_REPLICATE)
        if contrast:
            out = 127.5 + self.right_contrast * (out - 127.5)
        if colour:
            out *= np.array(gains, np.float32)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


NOMINAL = Perturbation()
FIELDS = {f.name for f in dataclasses.fields(Perturbation)}


class Schedule:
    """The perturbation in force at each episode count, from a schedule's text."""

    def __init__(self, text: str = ""):
        self.text = text.strip()
        self.changes: list[tuple[int, dict[str, float]]] = []
        if self.text:
            for part in self.text.split(";"):
                self.changes.append(_parse_change(part.strip()))
        episodes = [e for e, _ in self.changes]
        if episodes != sorted(set(episodes)):
            raise PerturbationError(f"perturbation episodes must increase, got {episodes}")
        self.states = []
        state = NOMINAL
        for _, values in self.changes:
            state = dataclasses.replace(state, **values)  # validated by Perturbation
            self.states.append(state)

    def index_at(self, episodes: int) -> int:
        """The index of the change in force after `episodes` episodes (-1: none yet)."""
        k = -1
        for i, (start, _) in enumerate(self.changes):
            if episodes >= start:
                k = i
        return k

    def state(self, index: int) -> Perturbation:
        return NOMINAL if index < 0 else self.states[index]

    def at(self, episodes: int) -> Perturbation:
        return self.state(self.index_at(episodes))


def _parse_change(part: str) -> tuple[int, dict[str, float]]:
    episode, sep, assignments = part.partition(":")
    if not sep or not episode.strip().isdigit():
        raise PerturbationError(f"a schedule entry must be EPISODE:field=value,..., got {part!r}")
    values: dict[str, float] = {}
    for item in assignments.split(","):
        name, eq, value = item.strip().partition("=")
        name = name.strip()
        if not eq:
            raise PerturbationError(f"{item!r} in {part!r} must be field=value")
        if name not in FIELDS:
            raise PerturbationError(f"unknown perturbation {name!r} (known: {', '.join(sorted(FIELDS))})")
        try:
            values[name] = float(value)
        except ValueError:
            raise PerturbationError(f"{name} must be a number, got {value.strip()!r}") from None
    return int(episode), values

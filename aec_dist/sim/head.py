"""The head's three joints and their control laws (SPEC §2-§3), in pure numpy.

All angles are in px (1 px = 90/320 degrees) and angular speeds in px/iteration.
Vergence is velocity-controlled; pan and tilt are acceleration-controlled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PX_DEG = 90.0 / 320.0
"""Degrees per px: the paper's eye camera is 320 px wide with a 90 degree field."""
JOINTS = ("pan", "tilt", "vergence")
"""Joint order of actions, errors and critics everywhere in the code."""
ACTIONS = np.array([-4.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 4.0])
"""The 9 actions of every joint: px (vergence) or px/iteration^2 (pan, tilt)."""
INTEROCULAR_M = 0.068
"""Distance between the two eyes' optical centres, metres."""


def deg_to_px(deg: float) -> float:
    return deg / PX_DEG


def px_to_rad(px: float | np.ndarray) -> float | np.ndarray:
    return np.deg2rad(np.asarray(px) * PX_DEG)


def fixation_vergence_px(distance_m: float, interocular_m: float = INTEROCULAR_M) -> float:
    """Vergence (px) that fixates a point straight ahead at this distance."""
    return deg_to_px(math.degrees(2.0 * math.atan(interocular_m / 2.0 / distance_m)))


@dataclass
class HeadState:
    pan: float = 0.0
    """px, positive = gaze to the right."""
    tilt: float = 0.0
    """px, positive = gaze up."""
    pan_speed: float = 0.0
    """px/iteration: the displacement pan actually made in the last iteration."""
    tilt_speed: float = 0.0
    vergence: float = 0.0
    """px, 0 = parallel optical axes, positive = eyes turned inward."""


class Head:
    """Applies action indices to a HeadState with the SPEC §3 clipping rules."""

    def __init__(self, pan_tilt_range_deg: float, vergence_max_deg: float):
        self.pan_tilt_limit = deg_to_px(pan_tilt_range_deg)
        self.vergence_max = deg_to_px(vergence_max_deg)
        self.state = HeadState()
        self.gains = np.ones(3)
        """Motor gains per joint (a perturbation, sim/perturb.py): an action a executes gain*a + drift."""
        self.drifts = np.zeros(3)

    def reset(self, vergence: float) -> None:
        self.state = HeadState(vergence=float(np.clip(vergence, 0.0, self.vergence_max)))

    def apply(self, action: np.ndarray) -> None:
        """action: three indices into ACTIONS, in JOINTS order."""
        s = self.state
        a_pan, a_tilt, a_verg = (ACTIONS[np.asarray(action, dtype=np.int64)] * self.gains + self.drifts).tolist()
        s.vergence = float(np.clip(s.vergence + a_verg, 0.0, self.vergence_max))
        s.pan, s.pan_speed = self._accelerate(s.pan, s.pan_speed, a_pan)
        s.tilt, s.tilt_speed = self._accelerate(s.tilt, s.tilt_speed, a_tilt)

    def _accelerate(self, angle: float, speed: float, accel: float) -> tuple[float, float]:
        # A joint stopped by its limit moved only to the limit: that displacement is its
        # speed, so the pursuit error matches what the eyes see (NOTES: otherwise the
        # "speed" runs on while the eyes stand still, and pursuit unlearns).
        new_angle = float(np.clip(angle + speed + accel, -self.pan_tilt_limit, self.pan_tilt_limit))
        return new_angle, new_angle - angle

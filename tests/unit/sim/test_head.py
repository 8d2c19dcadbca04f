"""Joint control laws and clipping (SPEC §3)."""

import numpy as np
import pytest

from aec_dist.sim.head import ACTIONS, Head, deg_to_px, fixation_vergence_px

ZERO = 4  # index of action 0


def act(pan=ZERO, tilt=ZERO, vergence=ZERO):
    return np.array([pan, tilt, vergence])


def test_action_set():
    assert ACTIONS.tolist() == [-4, -2, -1, -0.5, 0, 0.5, 1, 2, 4]


def test_vergence_is_velocity_controlled_and_clipped():
    head = Head(20.0, 20.0)
    head.reset(vergence=10.0)
    head.apply(act(vergence=8))  # +4
    assert head.state.vergence == 14.0
    head.apply(act())  # no lasting speed: velocity control
    assert head.state.vergence == 14.0
    head.reset(vergence=1.0)
    head.apply(act(vergence=0))  # -4 clipped at 0 (parallel eyes)
    assert head.state.vergence == 0.0
    head.reset(vergence=deg_to_px(20.0) - 1)
    head.apply(act(vergence=8))
    assert head.state.vergence == pytest.approx(deg_to_px(20.0))


def test_pan_tilt_are_acceleration_controlled():
    head = Head(20.0, 20.0)
    head.reset(vergence=5.0)
    head.apply(act(pan=6, tilt=1))  # +1, -2 px/iteration^2
    assert (head.state.pan_speed, head.state.pan) == (1.0, 1.0)
    assert (head.state.tilt_speed, head.state.tilt) == (-2.0, -2.0)
    head.apply(act(pan=6, tilt=ZERO))
    assert (head.state.pan_speed, head.state.pan) == (2.0, 3.0)
    assert (head.state.tilt_speed, head.state.tilt) == (-2.0, -4.0)


def test_clipped_joint_speed_is_its_executed_displacement():
    head = Head(10.0, 20.0)
    limit = deg_to_px(10.0)  # 35.56 px
    head.reset(vergence=5.0)
    for _ in range(6):
        head.apply(act(pan=8))  # +4 each: speeds 4, 8, ..., positions 4, 12, 24, 40 -> clipped
    assert head.state.pan == pytest.approx(limit)
    assert head.state.pan_speed == 0.0  # stands at the limit: it does not move
    head.apply(act(pan=0))  # -4: moves back at the speed it now has, not a phantom one
    assert head.state.pan_speed == -4.0 and head.state.pan == pytest.approx(limit - 4)


def test_fixation_vergence():
    assert fixation_vergence_px(2.0) == pytest.approx(np.degrees(2 * np.arctan(0.034 / 2.0)) * 320 / 90)
    assert fixation_vergence_px(0.5) > fixation_vergence_px(5.0)

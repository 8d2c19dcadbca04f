"""Perturbations on a real simulator: each changes exactly what it says, measured in the
executed joint movement or in the rendered images; schedules parse or fail clearly."""

import cv2
import numpy as np
import pytest

from aec_dist.config import Config, ConfigError
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import ACTIONS, fixation_vergence_px
from aec_dist.sim.perturb import NOMINAL, Perturbation, PerturbationError, Schedule

ZERO = int(np.flatnonzero(ACTIONS == 0)[0])
PLUS_2 = int(np.flatnonzero(ACTIONS == 2)[0])


@pytest.fixture(scope="module")
def env():
    e = BinocularHeadEnv(Config(eval_stimuli=2))
    yield e
    e.close()


def _images(env, perturbation, **options):
    env.set_perturbation(perturbation)
    env.reset(options={"stimulus": 0, "distance": 2.0, **options})
    left, right = np.split(env.render(), 2, axis=1)
    return left, right


def _shift(a, b):
    """(dx, dy) with b ~ a shifted by it, by phase correlation of the grey images."""
    grey = [cv2.cvtColor(x, cv2.COLOR_RGB2GRAY).astype(np.float64) for x in (a, b)]
    (dx, dy), _ = cv2.phaseCorrelate(*grey, cv2.createHanningWindow(grey[0].shape[::-1], cv2.CV_64F))
    return dx, dy


def _step_vergence(env, perturbation, action):
    env.set_perturbation(perturbation)
    env.reset(options={"stimulus": 0, "distance": 2.0})
    before = env.errors()["vergence"]
    env.step(np.array([ZERO, ZERO, action]))
    return env.errors()["vergence"] - before


def test_motor_gain_scales_the_executed_vergence_movement_and_the_disparity(env):
    assert _step_vergence(env, NOMINAL, PLUS_2) == pytest.approx(2.0)
    assert _step_vergence(env, Perturbation(vergence_gain=1.5), PLUS_2) == pytest.approx(3.0)
    assert _step_vergence(env, Perturbation(vergence_gain=0.67), PLUS_2) == pytest.approx(1.34)
    # in the images: the horizontal disparity between the eyes moves by 3 px, not 2
    disparity = []
    for p in (NOMINAL, Perturbation(vergence_gain=1.5)):
        env.set_perturbation(p)
        env.reset(options={"stimulus": 0, "distance": 2.0})
        start = _shift(*np.split(env.render(), 2, axis=1))[0]
        env.step(np.array([ZERO, ZERO, PLUS_2]))
        disparity.append(_shift(*np.split(env.render(), 2, axis=1))[0] - start)
    assert abs(disparity[0]) == pytest.approx(2.0, abs=0.35) and abs(disparity[1]) == pytest.approx(3.0, abs=0.35)


def test_pan_gain_and_drift_change_the_executed_pan(env):
    env.set_perturbation(Perturbation(pan_gain=1.5))
    env.reset(options={"stimulus": 0, "distance": 2.0})
    env.step(np.array([PLUS_2, ZERO, ZERO]))
    assert env.head.state.pan_speed == pytest.approx(3.0) and env.head.state.tilt_speed == 0.0
    env.set_perturbation(Perturbation(vergence_drift=0.5, tilt_drift=-0.25))
    env.reset(options={"stimulus": 0, "distance": 2.0})
    verg = env.head.state.vergence
    env.step(np.array([ZERO, ZERO, ZERO]))  # no action: the drift alone moves the joints
    assert env.head.state.vergence - verg == pytest.approx(0.5) and env.head.state.tilt_speed == pytest.approx(-0.25)


def test_right_eye_optics_change_the_right_image_only(env):
    left0, right0 = _images(env, NOMINAL)
    left1, right1 = _images(env, Perturbation(right_blur=1.0))
    np.testing.assert_array_equal(left1, left0)
    expected = cv2.GaussianBlur(right0.astype(np.float32), (0, 0), 1.0, borderType=cv2.BORDER_REPLICATE)
    np.testing.assert_array_equal(right1, np.clip(np.rint(expected), 0, 255).astype(np.uint8))
    sharpness = [cv2.Laplacian(cv2.cvtColor(x, cv2.COLOR_RGB2GRAY), cv2.CV_64F).var() for x in (right0, right1)]
    assert sharpness[1] < 0.6 * sharpness[0]
    _, right2 = _images(env, Perturbation(right_contrast=0.5, right_red=0.8))
    r0, r2 = right0.astype(np.float64), right2.astype(np.float64)
    assert r2[..., 1].std() == pytest.approx(0.5 * r0[..., 1].std(), rel=0.02)  # contrast halved
    assert r2[..., 0].mean() == pytest.approx(0.8 * (127.5 + 0.5 * (r0[..., 0].mean() - 127.5)), abs=0.6)


def test_a_vertical_misalignment_is_a_vertical_disparity_no_joint_removes(env):
    left, right = _images(env, Perturbation(right_vertical_px=2.0))
    dx, dy = _shift(left, right)
    assert abs(dx) < 0.2 and dy == pytest.approx(2.0, abs=0.15), (dx, dy)  # the right image 2 px lower
    assert env.errors()["vergence"] == pytest.approx(0.0)  # the ground truth has no vertical term


def test_the_interocular_distance_moves_the_true_fixation(env):
    p = Perturbation(interocular_m=0.1)
    left, right = _images(env, p)  # reset at zero vergence error: fixating with the true baseline
    assert abs(_shift(left, right)[0]) < 0.3  # no horizontal disparity: fixated
    assert env.head.state.vergence == pytest.approx(fixation_vergence_px(2.0, 0.1))
    assert fixation_vergence_px(2.0, 0.1) > fixation_vergence_px(2.0) + 1.0
    env.set_perturbation(NOMINAL)


def test_schedules_parse_and_bad_ones_fail_clearly():
    s = Schedule("5000:vergence_gain=1.5,right_blur=1;8000:vergence_gain=1")
    assert s.index_at(4999) == -1 and s.at(4999) == NOMINAL
    assert s.at(5000) == Perturbation(vergence_gain=1.5, right_blur=1.0)
    assert s.at(9000) == Perturbation(right_blur=1.0)  # unnamed fields keep their values
    assert s.at(9000).text() == "right_blur=1"
    for text, message in (("5000", "EPISODE:field=value"), ("5000:gain=2", "unknown perturbation 'gain'"),
                          ("5000:pan_gain=x", "pan_gain must be a number"), ("5000:pan_gain=50", r"\[0.1, 10\]"),
                          ("8000:pan_gain=2;5000:pan_gain=1", "must increase")):
        with pytest.raises(PerturbationError, match=message):
            Schedule(text)
    from aec_dist.run.inputs import check_inputs  # a bad --perturb is refused before anything starts

    with pytest.raises(ConfigError, match="perturb: unknown perturbation"):
        check_inputs(Config(perturb="10:vergence_gian=2"))

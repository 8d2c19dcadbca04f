"""The rendered images obey the geometry the method depends on (real pybullet)."""

import numpy as np
import pytest

from aec_dist.sim.head import HeadState
from aec_dist.sim.measure import gray, measure_shift
from aec_dist.sim.scene import Scene

FINE_L, FINE_R = slice(6, 9), slice(9, 12)  # parvo channels of the magno stack
PREV_L, CUR_L, CUR_R, PREV_R = slice(0, 3), slice(6, 9), slice(9, 12), slice(3, 6)


@pytest.mark.parametrize("distance", [0.5, 2.0, 5.0])
def test_vergence_error_is_horizontal_disparity(env, distance):
    for e in [-4, -2, -1, -0.5, 0.5, 1, 2, 4]:
        for k in (0, 3):
            env.reset(options={"stimulus": k, "distance": distance, "vergence_error": e})
            actual = env.errors()["vergence"]
            fine = env.magno()[0]
            dy, dx = measure_shift(fine[FINE_L], fine[FINE_R])
            # Right minus left: over-convergence moves the content right in the right eye.
            assert dx == pytest.approx(actual, abs=0.25), (distance, e, k)
            assert abs(dy) < 0.1
            if distance == 5.0 and e == -4:
                # Vergence is clipped at 0 (parallel eyes): at 5 m that is -2.77 px.
                assert actual == pytest.approx(-2.77, abs=0.01)
            else:
                assert actual == pytest.approx(e, abs=1e-9)


@pytest.mark.parametrize("joint,axis,sign", [("pan", 1, -1), ("tilt", 0, +1)])
def test_pursuit_error_is_image_motion(env, joint, axis, sign):
    # Eyes faster than the screen: content moves left (pan) or down (tilt, rows grow).
    for e in [-4, -2, -0.5, 0.5, 1, 3]:
        env.reset(options={"stimulus": 1, f"{joint}_error": e})
        for scale in (0, 1):
            stack = env.magno()[scale]
            for prev, cur in [(PREV_L, CUR_L), (PREV_R, CUR_R)]:
                shift = measure_shift(stack[prev], stack[cur])
                expected = sign * e * (1 if scale == 0 else 1 / 3)
                assert shift[axis] == pytest.approx(expected, abs=0.25 if scale == 0 else 0.1)
                assert abs(shift[1 - axis]) < 0.1


def test_zero_error_views_nearly_match(env):
    """Residual at zero error vs. the difference made by a 1 px error (quantified)."""
    def rms(a, b):
        return float(np.sqrt(np.mean((gray(a) - gray(b)) ** 2)))

    for k in range(3):
        env.reset(options={"stimulus": k, "distance": 2.0})
        fine = env.magno()[0].copy()
        binocular_zero = rms(fine[FINE_L], fine[FINE_R])
        env.reset(options={"stimulus": k, "distance": 2.0, "vergence_error": 1.0})
        fine1 = env.magno()[0]
        binocular_one = rms(fine1[FINE_L], fine1[FINE_R])
        assert binocular_zero < 0.15 * binocular_one, (k, binocular_zero, binocular_one)
        assert binocular_zero < 2.0  # grey levels

        # Eyes tracking a moving screen exactly: consecutive frames nearly match.
        env.reset(options={"stimulus": k, "pan_error": -2.0, "tilt_error": 1.0})
        env.head.state.pan_speed, env.head.state.tilt_speed = env.screen_speed  # match the screen
        env.step(np.array([4, 4, 4]))  # action index 4 = 0: keep the speed
        assert env.errors()["pan"] == pytest.approx(0) and env.errors()["tilt"] == pytest.approx(0)
        fine = env.magno()[0]
        assert rms(fine[PREV_L], fine[CUR_L]) < 0.15 * binocular_one
        assert rms(fine[PREV_R], fine[CUR_R]) < 2.0


def test_quarter_pixel_vergence_steps_are_smooth_at_5m(env):
    """No aliasing: 0.25 px vergence steps at 5 m move the disparity by 0.25 px each,
    and change the image by a similar small amount every step (no jumps, no freezes)."""
    for k in (2, 4):
        disparities, changes, previous = [], [], None
        for e in np.arange(0.0, 2.01, 0.25):
            env.reset(options={"stimulus": k, "distance": 5.0, "vergence_error": float(e)})
            fine = env.magno()[0].copy()
            disparities.append(measure_shift(fine[FINE_L], fine[FINE_R])[1])
            if previous is not None:
                changes.append(float(np.sqrt(np.mean((gray(fine[FINE_R]) - gray(previous)) ** 2))))
            previous = fine[FINE_R]
        steps = np.diff(disparities)
        assert np.all(np.abs(steps - 0.25) < 0.15), steps
        assert np.max(np.abs(np.array(disparities) - np.arange(0, 2.01, 0.25))) < 0.1
        changes = np.array(changes)
        assert changes.max() < 2.0 * changes.min(), changes
        # Small: a quarter-pixel step changes the 8-bit image by a few grey levels RMS.
        assert changes.max() < 12


def test_texture_is_upright_and_not_mirrored():
    scene = Scene(screen_width_deg=50.0)
    try:
        texture = np.full((256, 256, 3), 128, np.uint8)
        texture[:128, :128] = (255, 0, 0)  # top-left quadrant red
        scene.set_texture(texture)
        scene.set_screen(0.0, 0.0)
        left, _ = scene.render(HeadState(), distance_m=2.0)
        assert left[10, 10, 0] == 255 and left[10, 10, 1] == 0  # top-left of the image
        assert left[85, 85, 0] == 128 and left[10, 85, 0] == 128 and left[85, 10, 0] == 128
    finally:
        scene.close()

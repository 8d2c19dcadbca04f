"""Episodes, reset distributions, seeding and the Gymnasium interface (real pybullet)."""

import math

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from aec_dist.config import Config
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import deg_to_px, fixation_vergence_px


def test_gymnasium_interface(env):
    assert env.action_space == gym.spaces.MultiDiscrete([9, 9, 9])
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert {k: v.shape for k, v in obs.items()} == {
        "parvo_fine": (6, 32, 32), "parvo_coarse": (6, 32, 32),
        "magno_fine": (12, 32, 32), "magno_coarse": (12, 32, 32)}
    # Ground truth lives in info, never in the observation.
    assert set(info["errors"]) == {"pan", "tilt", "vergence"}
    assert not set(obs) & {"errors", "pan", "tilt", "vergence"}
    # parvo = [L_t, R_t] = the second half of magno = [L_t-1, R_t-1, L_t, R_t]
    np.testing.assert_array_equal(obs["parvo_fine"], obs["magno_fine"][6:])
    assert env.render().shape == (96, 192, 3)


def test_episode_is_ten_iterations_and_magno_carries_the_previous_frame(env):
    env.reset(seed=1)
    for t in range(10):
        before = env.magno().copy()
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not terminated
        assert truncated == (t == 9)
        np.testing.assert_array_equal(obs["magno_fine"][:6], before[0, 6:])  # t-1 of now = t of before
        np.testing.assert_array_equal(obs["magno_coarse"][:6], before[1, 6:])


def test_reset_distributions(env):
    cfg = env.config
    distances, speeds, directions, verg_errors = [], [], [], []
    env.reset(seed=0)
    for _ in range(100):  # one seeded sequence (a texture per 4 episodes): enough to see the ranges and the quarters
        _, info = env.reset()
        s = env.head.state
        assert (s.pan, s.tilt, s.pan_speed, s.tilt_speed) == (0, 0, 0, 0)
        vx, vy = info["screen_speed"]
        # Eyes at rest: the pursuit errors are minus the screen speed.
        assert info["errors"]["pan"] == -vx and info["errors"]["tilt"] == -vy
        distances.append(info["distance"])
        speeds.append(math.hypot(vx, vy))
        directions.append(math.atan2(vy, vx) % (2 * math.pi))
        verg_errors.append(info["errors"]["vergence"])
        # The initial vergence fixates some distance in the screen range.
        assert fixation_vergence_px(cfg.screen_distance_max) - 1e-9 <= s.vergence
        assert s.vergence <= fixation_vergence_px(cfg.screen_distance_min) + 1e-9
    distances, speeds, directions = map(np.array, (distances, speeds, directions))
    assert distances.min() >= 0.5 and distances.max() <= 5.0
    assert speeds.min() >= 0 and speeds.max() <= 4.0
    # Uniform: each quarter of the range gets roughly a quarter of the 100 draws (25 +- 4.3; these
    # draws: 15-32; the bound is 3.0 sd below, 22 of 150 was 2.9).
    for values, lo, hi in [(distances, 0.5, 5.0), (speeds, 0.0, 4.0), (directions, 0, 2 * math.pi)]:
        counts = np.histogram(values, bins=4, range=(lo, hi))[0]
        assert counts.min() > 12, counts
    assert np.std(verg_errors) > 3  # random initial vergence error (px)


def test_same_seed_same_episode_and_images(stimuli):
    from aec_dist.sim import BinocularHeadEnv

    def episode(env, seed):
        obs, info = env.reset(seed=seed)
        env.action_space.seed(seed)
        frames, infos = [obs["magno_fine"].copy()], [info]
        for _ in range(3):
            obs, _, _, _, info = env.step(env.action_space.sample())
            frames.append(obs["magno_coarse"].copy())
            infos.append(info)
        return frames, infos

    a, b = BinocularHeadEnv(stimuli=stimuli), BinocularHeadEnv(stimuli=stimuli)
    try:
        fa, ia = episode(a, 7)
        fb, ib = episode(b, 7)
        assert ia == ib
        for x, y in zip(fa, fb):
            np.testing.assert_array_equal(x, y)
        fc, ic = episode(a, 8)
        assert ic[0]["distance"] != ia[0]["distance"] and not np.array_equal(fc[0], fa[0])
    finally:
        a.close()
        b.close()


def test_controlled_errors(env):
    _, info = env.reset(options={"stimulus": 5, "distance": 2.0, "pan_error": 1.5, "tilt_error": -3.0})
    assert info["errors"] == pytest.approx({"pan": 1.5, "tilt": -3.0, "vergence": 0.0})
    assert info["screen_speed"] == [-1.5, 3.0]  # eyes at rest, screen at -error
    _, info = env.reset(options={"stimulus": 5, "vergence_error": -2.5})
    assert info["errors"] == pytest.approx({"pan": 0.0, "tilt": 0.0, "vergence": -2.5})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"stimulus": 0, "vergance_error": 1})
    with pytest.raises(ValueError, match="stimulus must be in"):
        env.reset(options={"stimulus": 100})  # the large test's 100 (Config().eval_large_stimuli)
    with pytest.raises(ValueError, match="action must be"):
        env.step(np.array([9, 0, 0]))


def test_pan_range_is_20_degrees_by_default(env):
    env.reset(options={"stimulus": 0})
    for _ in range(10):
        env.step(np.array([8, 4, 4]))
    assert env.head.state.pan == pytest.approx(deg_to_px(20.0))


@pytest.mark.parametrize("per_texture", [1, 4, 6])
def test_a_crop_serves_episodes_per_texture_episodes_turned_each_time(stimuli, per_texture):
    e = BinocularHeadEnv(Config(episodes_per_texture=per_texture), stimuli)
    try:
        e.reset(seed=3)
        loads, turns = [e.textures_loaded], [e.quarter_turns]
        for _ in range(2 * per_texture - 1):
            e.reset()
            loads.append(e.textures_loaded)
            turns.append(e.quarter_turns)
    finally:
        e.close()
    assert loads == [1] * per_texture + [2] * per_texture  # a new crop every per_texture episodes
    first = turns[:per_texture]
    assert len(set(first[:4])) == min(per_texture, 4)  # the four turns before any repeats

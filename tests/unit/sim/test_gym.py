"""The simulator as a registered Gymnasium environment."""

import gymnasium
import numpy as np
from gymnasium.utils.env_checker import check_env

import aec_dist
from aec_dist.config import Config


def test_make_by_name_passes_gymnasiums_checker():
    env = gymnasium.make(aec_dist.ENV_ID, config=Config(seed=3))
    try:
        check_env(env.unwrapped, skip_render_check=False)
        obs, info = env.reset(seed=3)
        assert env.observation_space.contains(obs) and set(info["errors"]) == {"pan", "tilt", "vergence"}
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert reward == 0.0 and not terminated and env.render().shape == (96, 192, 3)
    finally:
        env.close()


def test_the_registered_env_is_the_simulator_and_is_seeded():
    a = gymnasium.make(aec_dist.ENV_ID)
    b = gymnasium.make(aec_dist.ENV_ID)
    try:
        assert isinstance(a.unwrapped, aec_dist.sim.BinocularHeadEnv)
        np.testing.assert_array_equal(a.reset(seed=5)[0]["magno_fine"], b.reset(seed=5)[0]["magno_fine"])
    finally:
        a.close()
        b.close()

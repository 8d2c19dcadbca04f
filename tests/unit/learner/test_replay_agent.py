"""Replay buffer, epsilon-greedy, rewards, and one real episode."""

import numpy as np
import pytest

from aec_dist.learner.agent import Agent, choose, play_episode, reward
from aec_dist.learner.networks import init_weights
from aec_dist.learner.replay import ReplayBuffer


def test_replay_keeps_the_last_n_as_uint8_and_samples_uniformly():
    buf = ReplayBuffer(100)
    for episode in range(15):  # 150 transitions into 100 slots
        magno = np.full((10, 2, 12, 32, 32), episode, np.uint8)
        buf.add(magno, np.full((10, 3), episode), np.full((10, 3), float(episode), np.float32))
    assert len(buf) == 100 and buf.magno.dtype == np.uint8
    assert sorted(set(buf.rewards[:, 0].astype(int))) == list(range(5, 15))  # oldest 5 episodes gone
    rng = np.random.default_rng(0)
    batch = buf.sample(rng, 200)
    n = len(batch["counts"])  # 200 draws from 100: each distinct transition once, with its count
    assert batch["counts"].sum() == 200 and n < 100 and batch["counts"].min() >= 1
    assert batch["magno"].shape == (n, 2, 12, 32, 32) and batch["actions"].shape == (n, 3)
    np.testing.assert_array_equal(batch["magno"][:, 0, 0, 0, 0], batch["actions"][:, 0])  # rows stay together
    draws = []
    for _ in range(100):
        b = buf.sample(rng, 200)
        draws.append(np.repeat(b["rewards"][:, 0].astype(int), b["counts"]))
    counts = np.bincount(np.concatenate(draws), minlength=15)[5:]
    assert counts.min() > 0.8 * 2000 and counts.max() < 1.2 * 2000  # 10 episodes, 2000 draws each
    with pytest.raises(ValueError):
        ReplayBuffer(5).sample(rng, 1)


def test_epsilon_greedy_is_drawn_per_joint():
    rng = np.random.default_rng(0)
    q = np.zeros((3, 9))
    q[:, 4] = 1.0  # greedy: index 4 for every joint
    actions = np.stack([choose(q, 0.3, rng) for _ in range(20000)])
    random = actions != 4
    # a random draw is index 4 with prob 1/9: P(not 4) = 0.3 * 8/9 per joint, independently
    assert np.allclose(random.mean(axis=0), 0.3 * 8 / 9, atol=0.015)
    assert abs(np.corrcoef(random[:, 0], random[:, 1])[0, 1]) < 0.03
    assert np.all(choose(q, 0.0, rng) == 4)


def test_rewards():
    assert reward("new", 600, 0.05, 0.04) == pytest.approx(6.0)
    assert reward("new", 600, 0.04, 0.05) == pytest.approx(-6.0)
    assert reward("old", 600, 0.05, 0.04) == pytest.approx(-24.0)


def test_episode_transitions_and_their_rewards(env):
    net, _ = init_weights(0)
    agent = Agent(net)
    episode = play_episode(env, agent, np.random.default_rng(0), epsilon=0.05, reward_kind="new",
                           reward_scale=600.0, seed=3)
    assert episode.magno.shape == (10, 2, 12, 32, 32) and episode.magno.dtype == np.uint8
    assert episode.actions.shape == (10, 3) and episode.rewards.shape == (10, 3)
    assert episode.errors.shape == (11, 3)
    # The stored reward is C * (l_t - l_t+1) of the acting weights; pan and tilt share magno.
    looks = [agent.look(m) for m in episode.magno]
    for t in range(9):
        assert episode.rewards[t, 0] == pytest.approx(600 * (looks[t].loss["magno"] - looks[t + 1].loss["magno"]), rel=1e-4)
        assert episode.rewards[t, 2] == pytest.approx(600 * (looks[t].loss["parvo"] - looks[t + 1].loss["parvo"]), rel=1e-4)
    assert np.array_equal(episode.rewards[:, 0], episode.rewards[:, 1])
    summary = episode.summary()
    assert summary["errors/train_vergence"] == pytest.approx(abs(episode.errors[-1, 2]))
    assert {"rewards/pan", "losses/episode_magno"} <= set(summary)

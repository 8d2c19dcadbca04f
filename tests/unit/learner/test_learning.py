"""Learning on real simulator images: the autoencoders learn, the reward has the right
sign once they have, and with random weights the reconstruction ignores the errors."""

import numpy as np
import pytest
import torch

from aec_dist.learner.agent import Agent, reward
from aec_dist.learner.evaluation import controlled_error_set
from aec_dist.learner.networks import init_weights
from aec_dist.learner.optimiser import Adam
from aec_dist.learner.update import compute_gradients

ERRORS = (-6.0, -3.0, -1.0, 0.0, 1.0, 3.0, 6.0)
N_STIMULI = 5


@pytest.fixture(scope="module")
def trained(cached_env):
    """Autoencoders trained for 75 updates of 16 at rate 3e-3 on 120 real renders whose
    errors are mostly small (as a calibrated head's would be): N(0, 1.5) on one joint at a
    time. (Measured margins: losses at 0.19 / 0.17 of their start, the V's ends 1.26-1.42x
    its bottom, every step of it >= 0.91 % of the bottom, the rewards' signs 29 of 30; 75 of
    24 gave the same, with bf16 gradients too. 150 of 24 at 1e-3 gave 0.16 / 0.12, 1.22-1.45x
    and 0.80 %, on three times the samples; 80 of 48 at 1e-3 left a 0.1 % step.)"""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    draws = []
    for _ in range(120):
        joint = ["pan", "tilt", "vergence"][int(rng.integers(3))]
        draws.append((int(rng.integers(20)), joint, float(np.clip(rng.normal(0, 1.5), -6, 6))))
    magno: list = [None] * len(draws)
    for i in sorted(range(len(draws)), key=lambda i: draws[i][0]):  # each texture loaded once (62 loads: 4.4 -> 2.4 s)
        stimulus, joint, error = draws[i]
        cached_env.reset(options={"stimulus": stimulus, f"{joint}_error": error})
        magno[i] = cached_env.magno().copy()
    magno = np.stack(magno)
    net, weights = init_weights(0)
    random_set = controlled_error_set(cached_env, Agent(net), n_stimuli=N_STIMULI, errors=ERRORS)
    adam, flat, curve = Adam(net.sizes, net.n_ae_params, 3e-3, 3e-3), weights.flat.copy(), []
    zeros = np.zeros((16, 3))
    for _ in range(75):
        batch = {"magno": magno[rng.integers(0, len(magno), 16)], "actions": zeros.astype(np.int64),
                 "rewards": zeros.astype(np.float32)}
        grad, metrics = compute_gradients(net, batch)
        adam.step(flat, grad)
        net.set_flat(flat)
        curve.append((metrics["losses/ae_parvo"], metrics["losses/ae_magno"]))
    return net, np.array(curve), random_set


def test_reconstruction_loss_falls_within_a_hundred_updates(trained):
    _, curve, _ = trained
    start, end = curve[:10].mean(axis=0), curve[-10:].mean(axis=0)
    assert np.all(end < 0.3 * start), (start, end)


def test_random_weights_reconstruction_is_flat(trained):
    """Tolerance: the mean curve varies by less than 8 % of its level (measured: 0.3 % for
    vergence, 3-5 % for pan and tilt, whose screen motion slightly changes the view)."""
    _, _, random_set = trained
    for joint in ("pan", "tilt", "vergence"):
        mean = np.mean(random_set[joint]["recon"], axis=0)
        assert (mean.max() - mean.min()) / mean.mean() < 0.08, (joint, mean)


def test_trained_reconstruction_is_v_shaped(cached_env, trained):
    net, _, _ = trained
    result = controlled_error_set(cached_env, Agent(net), n_stimuli=N_STIMULI, errors=ERRORS)  # the random set's frames, cached
    for joint in ("pan", "tilt", "vergence"):
        mean = np.mean(result[joint]["recon"], axis=0)
        zero = ERRORS.index(0.0)
        assert mean.argmin() in (zero - 1, zero, zero + 1), (joint, mean)
        assert np.all(np.diff(mean[zero:]) > 0) and np.all(np.diff(mean[:zero + 1]) < 0), (joint, mean)
        assert mean[0] > 1.1 * mean[zero] and mean[-1] > 1.1 * mean[zero]


@pytest.mark.parametrize("joint,pathway", [("vergence", "parvo"), ("pan", "magno"), ("tilt", "magno")])
def test_new_reward_sign_follows_the_error(cached_env, trained, joint, pathway):
    """From error 3: action -2 (to 1) is rewarded, action +1 (to 4) is punished."""
    agent = Agent(trained[0])
    index = {"pan": 0, "tilt": 1, "vergence": 2}[joint]
    toward, away = [], []
    for k in range(N_STIMULI):
        for action, out in ((1, toward), (6, away)):  # ACTIONS[1] = -2, ACTIONS[6] = +1
            cached_env.reset(options={"stimulus": k, f"{joint}_error": 3.0})
            before = agent.look(cached_env.magno()).loss[pathway]
            a = np.full(3, 4)
            a[index] = action
            cached_env.step(a)
            assert cached_env.errors()[joint] == pytest.approx(1.0 if action == 1 else 4.0)
            out.append(reward("new", 600.0, before, agent.look(cached_env.magno()).loss[pathway]))
    assert np.mean(toward) > 0 and np.mean(away) < 0, (toward, away)
    assert sum(r > 0 for r in toward) >= N_STIMULI - 1 and sum(r < 0 for r in away) >= N_STIMULI - 1

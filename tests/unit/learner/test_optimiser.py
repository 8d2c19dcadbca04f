"""The optimiser: our Adam is torch's Adam bit for bit, the learning-rate schedules, Polyak averaging."""

import numpy as np
import pytest
import torch

from aec_dist.config import Config
from aec_dist.learner.networks import init_weights
from aec_dist.learner.optimiser import Adam, Polyak, lr_factor, lr_factor_at


def test_adam_is_torch_adam_bit_for_bit():
    rng = np.random.default_rng(2)
    net, weights = init_weights(2)
    ours = Adam(net.sizes, net.n_ae_params, ae_lr=5e-4, critic_lr=1e-3)
    flat = weights.flat.copy()
    params = [p for p in net.parameters()]
    n_ae = len(list(net.ae.parameters()))
    reference = torch.optim.Adam([{"params": params[:n_ae], "lr": 5e-4}, {"params": params[n_ae:], "lr": 1e-3}],
                                 fused=True)
    for _ in range(5):
        grad = rng.normal(size=net.n_params).astype(np.float32)
        grad.flags.writeable = False  # as Ray delivers it: only read
        ours.step(flat, grad)
        offset = 0
        for p in params:
            p.grad = torch.from_numpy(grad[offset:offset + p.numel()].reshape(p.shape).copy())
            offset += p.numel()
        reference.step()
    np.testing.assert_array_equal(flat, net.get_flat())  # bit for bit
    offset = 0
    for p in params:  # and the moments
        for ours_state, theirs in ((ours.exp_avg, "exp_avg"), (ours.exp_avg_sq, "exp_avg_sq")):
            np.testing.assert_array_equal(ours_state[offset:offset + p.numel()].numpy(),
                                          reference.state[p][theirs].reshape(-1).numpy())
        offset += p.numel()



def test_learning_rate_schedules():
    assert lr_factor("constant", 0.1, 500, 1000) == 1.0
    assert lr_factor("linear", 0.1, 1, 1000) == 1.0 and lr_factor("cosine", 0.1, 1, 1000) == 1.0
    assert lr_factor("linear", 0.1, 501, 1000) == pytest.approx(0.55)
    assert lr_factor("cosine", 0.1, 501, 1000) == pytest.approx(0.55)  # half way: the mean of 1 and 0.1
    assert lr_factor("cosine", 0.1, 251, 1000) == pytest.approx(0.1 + 0.9 * (1 + np.cos(np.pi / 4)) / 2)
    assert lr_factor("linear", 0.1, 5000, 1000) == pytest.approx(0.1)  # after --episodes: the final rate
    assert lr_factor("cosine", 0.2, 1001, 1000) == pytest.approx(0.2)



def test_the_default_schedule_decays_over_5000_updates_whatever_the_run_length():
    """The measured setting (docs/results.md, arm C): any --episodes, 0 (until stopped) included."""
    for episodes in (0, 1000, 10_000):
        cfg = Config(episodes=episodes)
        assert lr_factor_at(cfg, 1) == 1.0 and lr_factor_at(cfg, 2501) == pytest.approx(0.55)
        assert lr_factor_at(cfg, 5001) == lr_factor_at(cfg, 20_000) == pytest.approx(0.1)  # held after
    assert lr_factor_at(Config(lr_schedule="constant"), 20_000) == 1.0  # the paper's
    assert lr_factor_at(Config(lr_decay_episodes=100), 51) == pytest.approx(0.55)



def test_a_scaled_adam_step_is_torch_adam_at_the_scaled_rate():
    rng = np.random.default_rng(7)
    net, weights = init_weights(7)
    ours, theirs = (Adam(net.sizes, net.n_ae_params, 5e-4, 1e-3) for _ in range(2))
    a, b = weights.flat.copy(), weights.flat.copy()
    for scale in (1.0, 0.5, 0.25):
        grad = rng.normal(size=net.n_params).astype(np.float32)
        ours.step(a, grad, lr_scale=scale)
        theirs.groups = [(t, lr * scale) for t, lr in theirs.groups]  # the same kernel at the scaled rates
        theirs.step(b, grad)
        theirs.groups = [(t, lr / scale) for t, lr in theirs.groups]
    np.testing.assert_array_equal(a, b)



def test_polyak_averaging_warms_up_then_averages():
    avg = Polyak(np.zeros(3, np.float32), decay=0.9)
    avg.update(np.ones(3, np.float32))  # t = 1: d = min(0.9, 2/11)
    np.testing.assert_allclose(avg.avg, 1 - 2 / 11, rtol=1e-6)
    for _ in range(200):
        avg.update(np.full(3, 2.0, np.float32))
    np.testing.assert_allclose(avg.avg, 2.0, rtol=1e-5)  # a constant input is its own average
    steady = Polyak(np.zeros(1, np.float32), decay=0.5, updates=1000)  # resumed: no warm-up left
    steady.update(np.ones(1, np.float32))
    assert steady.avg[0] == pytest.approx(0.5)

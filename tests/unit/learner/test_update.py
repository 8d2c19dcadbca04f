"""The fused kernel equals autograd on the whole loss, and our Adam is torch's Adam."""

import os

import numpy as np
import pytest
import torch

from aec_dist.config import Config
from aec_dist.learner.networks import init_weights
from aec_dist.learner.update import (
    NATIVE_BF16_ENV,
    Adam,
    Polyak,
    PrecisionError,
    compute_gradients,
    cpu_has_native_bf16,
    lr_factor,
    lr_factor_at,
    native_bf16,
    resolve_precision,
)


def random_batch(rng, n=16):
    return {"magno": rng.integers(0, 256, (n, 2, 12, 32, 32), dtype=np.uint8),
            "actions": rng.integers(0, 9, (n, 3)).astype(np.int64),
            "rewards": rng.normal(scale=2.0, size=(n, 3)).astype(np.float32)}


@pytest.mark.parametrize("options", [{}, {"counts": True}, {"huber_delta": 0.5}, {"critic_clip": 0.05}])
def test_gradients_equal_autograd_on_the_whole_loss(options):
    """The hand-written GEMM backward against autograd through the networks' own forward
    (whose forward is the conv formulation: test_networks), with repeated draws, another
    Huber delta and clipped critics."""
    rng = np.random.default_rng(0)
    net, _ = init_weights(0)
    batch = random_batch(rng)
    batch["rewards"] *= 5  # errors past both deltas
    if options.pop("counts", False):
        batch["counts"] = rng.integers(1, 4, size=len(batch["actions"]))
    grad, metrics = compute_gradients(net, batch, **options, impl="fused")
    expected, expected_metrics = compute_gradients(net, batch, **options, impl="autograd")
    # float32 with other summation orders (and the input scaling folded into the weights):
    # equal to float tolerance, measured max |difference| / max |gradient| ~ 1e-7
    assert np.abs(grad - expected).max() <= 1e-4 * np.abs(expected).max()
    np.testing.assert_allclose(grad, expected, rtol=2e-3, atol=2e-6)
    assert metrics.keys() == expected_metrics.keys()
    for key, value in expected_metrics.items():
        assert metrics[key] == pytest.approx(value, rel=1e-4), key
    assert metrics["losses/ae_magno"] == pytest.approx(
        (metrics["losses/ae_magno_fine"] + metrics["losses/ae_magno_coarse"]) / 2)
    if "critic_clip" in options:
        assert min(metrics[f"grads/critic_{j}_norm"] for j in ("pan", "tilt", "vergence")) > options["critic_clip"]


@pytest.mark.parametrize("impl", ["fused", "autograd"])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_repeated_draws_sent_once_with_their_counts_give_the_same_update(precision, impl):
    """A batch of distinct transitions with counts is the batch with each one repeated."""
    rng = np.random.default_rng(4)
    net, _ = init_weights(4)
    distinct = random_batch(rng, n=12)
    counts = rng.integers(1, 4, size=12)
    repeated = {k: np.repeat(v, counts, axis=0) for k, v in distinct.items()}
    g_rep, m_rep = compute_gradients(net, repeated, precision, impl=impl)
    g_cnt, m_cnt = compute_gradients(net, {**distinct, "counts": counts}, precision, impl=impl)
    tolerance = 1e-5 if precision == "fp32" else 0.02  # bf16: other roundings of the same sums
    assert np.linalg.norm(g_cnt - g_rep) <= tolerance * np.linalg.norm(g_rep)
    for key, value in m_rep.items():
        assert m_cnt[key] == pytest.approx(value, rel=tolerance)
    ones, _ = compute_gradients(net, {**distinct, "counts": np.ones(12, int)}, precision, impl=impl)
    np.testing.assert_array_equal(ones, compute_gradients(net, distinct, precision, impl=impl)[0])


def test_bf16_gradients_are_close_to_fp32():
    rng = np.random.default_rng(3)
    net, _ = init_weights(3)
    batch = random_batch(rng, n=64)
    g32, m32 = compute_gradients(net, batch, "fp32")
    g16, m16 = compute_gradients(net, batch, "bf16")
    n_ae = net.n_ae_params
    relative = np.linalg.norm(g16[:n_ae] - g32[:n_ae]) / np.linalg.norm(g32[:n_ae])
    cosine = g16[:n_ae] @ g32[:n_ae] / np.linalg.norm(g16[:n_ae]) / np.linalg.norm(g32[:n_ae])
    assert relative < 0.05 and cosine > 0.999, (relative, cosine)
    assert m16["losses/ae_magno"] == pytest.approx(m32["losses/ae_magno"], rel=0.01)


def _cpuinfo_flags() -> set[str]:
    for line in open("/proc/cpuinfo"):
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def test_the_native_bf16_probe_agrees_with_the_cpus_flags():
    assert cpu_has_native_bf16() == bool(_cpuinfo_flags() & {"amx_bf16", "avx512_bf16"})


@pytest.mark.precision
def test_auto_precision_is_bf16_exactly_where_bf16_is_native():
    """Derived from the detection (and AEC_NATIVE_BF16, which CI sets to 0 in a second pass),
    never from the machine the test was written on."""
    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"
    assert resolve_precision("auto") == ("bf16" if native_bf16() else "fp32")
    if os.environ.get(NATIVE_BF16_ENV) == "0":
        assert resolve_precision("auto") == "fp32"


def test_the_override_forces_fp32_anywhere_and_native_bf16_only_where_it_exists(monkeypatch):
    monkeypatch.setenv(NATIVE_BF16_ENV, "0")
    assert not native_bf16() and resolve_precision("auto") == "fp32"
    monkeypatch.setenv(NATIVE_BF16_ENV, "1")
    if cpu_has_native_bf16():
        assert resolve_precision("auto") == "bf16"
    else:
        with pytest.raises(PrecisionError, match="no native bf16"):
            resolve_precision("auto")
    monkeypatch.setenv(NATIVE_BF16_ENV, "yes")
    with pytest.raises(PrecisionError, match="must be 0 or 1"):
        resolve_precision("auto")
    assert resolve_precision("fp32") == "fp32"  # an explicit precision never reads it


@pytest.mark.parametrize("impl", ["fused", "autograd"])
def test_critics_do_not_train_the_encoders(impl):
    """Codes reach the critics with the gradient stopped: other rewards, same AE gradients."""
    rng = np.random.default_rng(1)
    net, _ = init_weights(1)
    batch = random_batch(rng)
    g1, _ = compute_gradients(net, batch, impl=impl)
    g2, _ = compute_gradients(net, {**batch, "rewards": batch["rewards"] * 10 + 3}, impl=impl)
    n_ae = net.n_ae_params
    np.testing.assert_array_equal(g1[:n_ae], g2[:n_ae])
    assert not np.array_equal(g1[n_ae:], g2[n_ae:])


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


@pytest.mark.parametrize("impl", ["fused", "autograd"])
def test_huber_delta_and_critic_clipping(impl):
    rng = np.random.default_rng(8)
    net, _ = init_weights(8)
    batch = random_batch(rng)
    batch["rewards"] *= 5  # errors past both deltas
    g1, m1 = compute_gradients(net, batch, impl=impl)
    g_half, m_half = compute_gradients(net, batch, huber_delta=0.5, impl=impl)
    n_ae = net.n_ae_params
    np.testing.assert_array_equal(g1[:n_ae], g_half[:n_ae])  # the autoencoders do not see it
    assert all(m_half[f"losses/critic_{j}"] < m1[f"losses/critic_{j}"] for j in ("pan", "tilt", "vergence"))
    norms = {j: m1[f"grads/critic_{j}_norm"] for j in ("pan", "tilt", "vergence")}
    clip = min(norms.values()) / 2
    g_clip, m_clip = compute_gradients(net, batch, critic_clip=clip, impl=impl)
    np.testing.assert_array_equal(g_clip[:n_ae], g1[:n_ae])
    offset = n_ae
    for j in ("pan", "tilt", "vergence"):
        n = sum(p.numel() for p in net.critic[j].parameters())
        part, full = g_clip[offset:offset + n], g1[offset:offset + n]
        assert np.linalg.norm(part) == pytest.approx(clip, rel=1e-4)  # each critic on its own
        np.testing.assert_allclose(part, full * (clip / norms[j]), rtol=1e-4, atol=1e-9)
        assert m_clip[f"grads/critic_{j}_norm"] == pytest.approx(norms[j])  # the norm before clipping
        offset += n
    assert m1["grads/ae_magno_norm"] > 0 and m1["grads/ae_parvo_norm"] > 0

"""The fused kernel equals autograd on the whole loss, with repeated draws, in bf16, and the critics apart."""


import numpy as np
import pytest

from aec_dist.learner.networks import init_weights
from aec_dist.learner.update import compute_gradients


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
    distinct = random_batch(rng, n=6)
    counts = rng.integers(1, 4, size=6)  # 2 3 1 1 3 1: 11 rows
    repeated = {k: np.repeat(v, counts, axis=0) for k, v in distinct.items()}
    g_rep, m_rep = compute_gradients(net, repeated, precision, impl=impl)
    g_cnt, m_cnt = compute_gradients(net, {**distinct, "counts": counts}, precision, impl=impl)
    tolerance = 1e-5 if precision == "fp32" else 0.02  # bf16: other roundings of the same sums
    assert np.linalg.norm(g_cnt - g_rep) <= tolerance * np.linalg.norm(g_rep)
    for key, value in m_rep.items():
        assert m_cnt[key] == pytest.approx(value, rel=tolerance)
    ones, _ = compute_gradients(net, {**distinct, "counts": np.ones(6, int)}, precision, impl=impl)
    np.testing.assert_array_equal(ones, compute_gradients(net, distinct, precision, impl=impl)[0])


def test_bf16_gradients_are_close_to_fp32():
    rng = np.random.default_rng(3)
    net, _ = init_weights(3)
    batch = random_batch(rng, n=16)  # (measured: relative 0.022, cosine 0.99977; on 64: 0.016, 0.99988)
    g32, m32 = compute_gradients(net, batch, "fp32")
    g16, m16 = compute_gradients(net, batch, "bf16")
    n_ae = net.n_ae_params
    relative = np.linalg.norm(g16[:n_ae] - g32[:n_ae]) / np.linalg.norm(g32[:n_ae])
    cosine = g16[:n_ae] @ g32[:n_ae] / np.linalg.norm(g16[:n_ae]) / np.linalg.norm(g32[:n_ae])
    assert relative < 0.05 and cosine > 0.999, (relative, cosine)
    assert m16["losses/ae_magno"] == pytest.approx(m32["losses/ae_magno"], rel=0.01)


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

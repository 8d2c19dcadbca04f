"""compute-then-apply equals autograd on the whole loss, and our Adam is torch's Adam."""

import os

import numpy as np
import pytest
import torch

from aec_dist.learner.networks import init_weights
from aec_dist.learner.update import (
    NATIVE_BF16_ENV,
    Adam,
    PrecisionError,
    compute_gradients,
    cpu_has_native_bf16,
    native_bf16,
    resolve_precision,
)
from tests.learner.reference import reference_total_loss


def random_batch(rng, n=16):
    return {"magno": rng.integers(0, 256, (n, 2, 12, 32, 32), dtype=np.uint8),
            "actions": rng.integers(0, 9, (n, 3)).astype(np.int64),
            "rewards": rng.normal(scale=2.0, size=(n, 3)).astype(np.float32)}


def test_gradients_equal_autograd_on_the_whole_loss():
    """The hand-written GEMM backward against autograd through an independent conv model."""
    rng = np.random.default_rng(0)
    net, _ = init_weights(0)
    batch = random_batch(rng)
    grad, metrics = compute_gradients(net, batch)
    net.zero_grad()
    reference_total_loss(net, batch).backward()
    expected = torch.cat([p.grad.reshape(-1) for p in net.parameters()]).numpy()
    # float32 with other summation orders (GEMM vs conv): equal to float tolerance,
    # measured max |difference| / max |gradient| ~ 1e-6
    assert np.abs(grad - expected).max() <= 1e-4 * np.abs(expected).max()
    np.testing.assert_allclose(grad, expected, rtol=2e-3, atol=2e-6)
    assert metrics["losses/ae_magno"] == pytest.approx(
        (metrics["losses/ae_magno_fine"] + metrics["losses/ae_magno_coarse"]) / 2)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_repeated_draws_sent_once_with_their_counts_give_the_same_update(precision):
    """A batch of distinct transitions with counts is the batch with each one repeated."""
    rng = np.random.default_rng(4)
    net, _ = init_weights(4)
    distinct = random_batch(rng, n=12)
    counts = rng.integers(1, 4, size=12)
    repeated = {k: np.repeat(v, counts, axis=0) for k, v in distinct.items()}
    g_rep, m_rep = compute_gradients(net, repeated, precision)
    g_cnt, m_cnt = compute_gradients(net, {**distinct, "counts": counts}, precision)
    tolerance = 1e-5 if precision == "fp32" else 0.02  # bf16: other roundings of the same sums
    assert np.linalg.norm(g_cnt - g_rep) <= tolerance * np.linalg.norm(g_rep)
    for key, value in m_rep.items():
        assert m_cnt[key] == pytest.approx(value, rel=tolerance)
    ones, _ = compute_gradients(net, {**distinct, "counts": np.ones(12, int)}, precision)
    np.testing.assert_array_equal(ones, compute_gradients(net, distinct, precision)[0])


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


def test_critics_do_not_train_the_encoders():
    """Codes reach the critics with the gradient stopped: other rewards, same AE gradients."""
    rng = np.random.default_rng(1)
    net, _ = init_weights(1)
    batch = random_batch(rng)
    g1, _ = compute_gradients(net, batch)
    g2, _ = compute_gradients(net, {**batch, "rewards": batch["rewards"] * 10 + 3})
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

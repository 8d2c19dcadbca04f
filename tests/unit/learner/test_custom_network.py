"""A network changed in its definition only (one more hidden layer in every autoencoder)
acts and learns through autograd, and the fused kernel refuses it instead of computing
the SPEC network's gradients for it."""

import numpy as np
import pytest
import torch
from torch import nn

from aec_dist.learner.agent import Agent, play_episode
from aec_dist.learner.fused import resolve_update_impl, supports_fused
from aec_dist.learner.networks import HIDDEN, AECNet, DeeperAutoencoder, PatchAutoencoder, spec_autoencoder
from aec_dist.learner.optimiser import Adam
from aec_dist.learner.replay import ReplayBuffer
from aec_dist.learner.update import compute_gradients


def with_change(change):
    """The SPEC autoencoder with one thing changed in place."""
    def build(pathway: str) -> PatchAutoencoder:
        ae = spec_autoencoder(pathway)
        change(ae)
        return ae
    return build


def random_batch(rng, n=8):
    return {"magno": rng.integers(0, 256, (n, 2, 12, 32, 32), dtype=np.uint8),
            "actions": rng.integers(0, 9, (n, 3)).astype(np.int64),
            "rewards": rng.normal(size=(n, 3)).astype(np.float32)}


def test_auto_is_fused_for_the_spec_network_only_and_fused_refuses_the_others():
    spec, deeper = AECNet(), AECNet(autoencoder=DeeperAutoencoder)
    assert supports_fused(spec) and resolve_update_impl("auto", spec) == "fused"
    assert not supports_fused(deeper) and resolve_update_impl("auto", deeper) == "autograd"
    assert deeper.n_params == spec.n_params + 2 * sum(h * h + h for h in HIDDEN.values())
    with pytest.raises(ValueError, match="DeeperAutoencoder.*--update-impl autograd"):
        compute_gradients(deeper, random_batch(np.random.default_rng(0)), impl="fused")
    # the same class, other modules: seen too
    for change, why in ((lambda ae: setattr(ae, "act", nn.LeakyReLU(0.1)), "slope 0.1"),
                        (lambda ae: setattr(ae, "act", nn.Tanh()), "Tanh"),
                        (lambda ae: setattr(ae, "norm", nn.LayerNorm(ae.enc2.out_features)), "norm"),
                        (lambda ae: setattr(ae, "dec", nn.Linear(ae.dec.in_features, ae.dec.out_features, bias=False)),
                         "without bias")):
        net = AECNet(autoencoder=with_change(change))
        assert resolve_update_impl("auto", net) == "autograd"
        with pytest.raises(ValueError, match=why):
            resolve_update_impl("fused", net)
    with pytest.raises(ValueError, match="must be one of"):
        resolve_update_impl("gemm", spec)


@pytest.fixture
def one_thread():
    """As a worker runs (and far quicker than two threads on a busy machine)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def test_a_deeper_network_acts_and_learns_on_real_episodes(env, one_thread):
    torch.manual_seed(0)
    net = AECNet(autoencoder=DeeperAutoencoder)
    agent, rng = Agent(net), np.random.default_rng(0)
    buffer = ReplayBuffer(100, patches=True)
    for _ in range(3):  # its own episodes: the looks and rewards are the deeper network's
        episode = play_episode(env, agent, rng, epsilon=0.05, reward_kind="new", reward_scale=600.0)
        buffer.add(episode.magno, episode.actions, episode.rewards)
        assert np.isfinite(episode.rewards).all() and episode.losses["magno"] > 0
    states = buffer.state()["magno"]
    before = agent.look(states).loss
    flat = net.get_flat()
    adam = Adam(net.sizes, net.n_ae_params, 1e-3, 1e-3)
    curve = []
    for _ in range(20):
        grad, metrics = compute_gradients(net, buffer.sample(rng, 16), impl="auto")
        adam.step(flat, grad)
        net.set_flat(flat)
        curve.append((metrics["losses/ae_parvo"], metrics["losses/ae_magno"]))
    curve = np.array(curve)
    assert np.all(curve[-5:].mean(axis=0) < 0.85 * curve[:5].mean(axis=0)), curve  # measured: 0.70, 0.45
    after = agent.look(states).loss  # acting sees the trained weights (measured: 0.62, 0.37 of before)
    for pathway in ("parvo", "magno"):
        assert after[pathway].mean() < 0.85 * before[pathway].mean(), (pathway, after[pathway].mean(), before[pathway].mean())


def test_a_network_chosen_by_flag_trains_checkpoints_and_is_kept_by_a_continuation(tmp_path, one_thread):
    """--network deeper, end to end through the single-process trainer (autograd, the fused
    kernel does not compute it): a few episodes change its weights, its checkpoint carries
    its layout, a continuation keeps it and refuses another network."""
    from aec_dist.config import Config
    from aec_dist.learner import checkpoint
    from aec_dist.learner.networks import make_network
    from aec_dist.learner.trainer import Trainer
    from aec_dist.run import resume

    config = Config(network="deeper", batch_size=8, buffer_size=40, eval_stimuli=1, eval_large_stimuli=1,
                    episodes=3, run_dir=str(tmp_path / "deep"))
    trainer = Trainer(config)
    try:
        start = trainer.flat.copy()
        for _ in range(3):
            metrics = trainer.train_episode()
        assert np.isfinite(metrics["losses/ae_magno"]) and not np.array_equal(trainer.flat, start)
        assert resolve_update_impl(config.update_impl, trainer.net) == "autograd"
        checkpoint.save(trainer.checkpoint(), tmp_path / "deep" / checkpoint.FILE_NAME)
    finally:
        trainer.close()
    ckpt = checkpoint.load(tmp_path / "deep")
    assert ckpt.layout == make_network("deeper").layout != AECNet().layout
    c = resume.plan({"resume": str(tmp_path / "deep"), "episodes": 6}, [])
    assert c.config.network == "deeper"
    with pytest.raises(resume.ResumeError, match="--network 'spec' differs from the run's 'deeper'"):
        resume.plan({"resume": str(tmp_path / "deep"), "episodes": 6, "network": "spec"}, [])
    with pytest.raises(ValueError, match="network must be one of spec, deeper"):
        make_network("wider")

"""What a parameter server continues from: its own run's checkpoint, else --resume, else nothing."""

import dataclasses

import pytest
import torch

from aec_dist.config import Config
from aec_dist.learner import checkpoint
from aec_dist.learner.checkpoint import Checkpoint, CheckpointError
from aec_dist.learner.networks import init_weights
from aec_dist.param_server.durability import restore_source


@pytest.fixture()
def net_and_ckpt():
    net, weights = init_weights(3)
    zeros = torch.zeros(net.n_params)
    adam = {"step": 0, "exp_avg": zeros, "exp_avg_sq": zeros.clone()}
    return net, Checkpoint(config=Config(seed=3), version=7, weights=weights.flat, adam=adam,
                           layout=net.layout, counters={"episodes": 70}, run_id="run-a")


def test_own_checkpoint_wins_then_resume_then_nothing(tmp_path, net_and_ckpt):
    net, ckpt = net_and_ckpt
    own = checkpoint.save(ckpt, tmp_path / "run" / "checkpoint.pt")
    other = checkpoint.save(dataclasses.replace(ckpt, version=3, run_id="run-b"), tmp_path / "other" / "checkpoint.pt")
    path, loaded = restore_source(own, "run-a", str(other), net.layout)
    assert path == own and loaded.version == 7  # after a crash the run continues from its own state
    path, loaded = restore_source(own, "run-c", str(other), net.layout)
    assert path == other and loaded.version == 3  # another run's file in the directory is not ours
    assert restore_source(own, "run-c", "", net.layout) == (None, None)
    assert restore_source(tmp_path / "missing.pt", "run-a", "", net.layout) == (None, None)


def test_own_checkpoint_of_another_network_or_corrupt_is_refused(tmp_path, net_and_ckpt):
    net, ckpt = net_and_ckpt
    own = checkpoint.save(ckpt, tmp_path / "run" / "checkpoint.pt")
    with pytest.raises(CheckpointError, match="different network"):
        restore_source(own, "run-a", "", [("x", (3,))] + net.layout[1:])
    own.write_bytes(own.read_bytes()[:100])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):  # never silently started over
        restore_source(own, "run-a", "", net.layout)

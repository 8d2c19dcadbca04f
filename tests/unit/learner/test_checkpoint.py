"""Checkpoints round-trip exactly; corrupt, truncated or mismatched files are refused."""

import numpy as np
import pytest
import torch

from aec_dist.config import Config
from aec_dist.learner import checkpoint
from aec_dist.learner.checkpoint import Checkpoint, CheckpointError
from aec_dist.learner.networks import init_weights
from aec_dist.learner.optimiser import Adam


@pytest.fixture()
def ckpt():
    net, weights = init_weights(3)
    adam = Adam(net.sizes, net.n_ae_params, 5e-4, 5e-4)
    rng = np.random.default_rng(0)
    for _ in range(3):
        adam.step(weights.flat, rng.normal(size=net.n_params).astype(np.float32))
    return Checkpoint(config=Config(seed=3, reward="old"), version=3, weights=weights.flat, adam=adam.state_dict(),
                      layout=net.layout, counters={"episodes": 30, "updates_dropped": 2})


def test_round_trip_is_exact(tmp_path, ckpt):
    path = checkpoint.save(ckpt, tmp_path / "run" / "checkpoint.pt")
    assert [p.name for p in path.parent.iterdir()] == ["checkpoint.pt"]  # no temporary left behind
    back = checkpoint.load(tmp_path / "run", expected_layout=ckpt.layout)  # a run dir works too
    np.testing.assert_array_equal(back.weights, ckpt.weights)
    assert torch.equal(back.adam["exp_avg"], ckpt.adam["exp_avg"])
    assert torch.equal(back.adam["exp_avg_sq"], ckpt.adam["exp_avg_sq"])
    assert back.adam["step"] == 3 and back.version == 3
    assert back.config == ckpt.config and back.counters == ckpt.counters and back.layout == ckpt.layout


def test_a_failed_write_keeps_the_previous_checkpoint(tmp_path, ckpt, monkeypatch):
    path = checkpoint.save(ckpt, tmp_path / "checkpoint.pt")
    before = path.read_bytes()

    def broken_fsync(fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(checkpoint.os, "fsync", broken_fsync)
    with pytest.raises(OSError):
        checkpoint.save(ckpt, path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


@pytest.mark.parametrize("damage,message", [
    ("truncate", "corrupt or truncated"),
    ("flip", "corrupt"),
    ("garbage", "corrupt or truncated"),
    ("empty", "corrupt or truncated"),
])
def test_damaged_files_are_refused(tmp_path, ckpt, damage, message):
    path = checkpoint.save(ckpt, tmp_path / "checkpoint.pt")
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        data = data[: len(data) // 2]
    elif damage == "flip":  # inside the weights' bytes, where only the checksum notices
        i = data.find(ckpt.weights[100:108].tobytes())
        assert i > 0
        data[i] ^= 0xFF
    elif damage == "garbage":
        data = bytearray(b"not a checkpoint at all" * 10)
    else:
        data = bytearray()
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match=message):
        checkpoint.load(path)


def test_mismatches_are_refused(tmp_path, ckpt):
    with pytest.raises(CheckpointError, match="no checkpoint at"):
        checkpoint.load(tmp_path / "nothing.pt")
    path = checkpoint.save(ckpt, tmp_path / "checkpoint.pt")
    other_layout = [("x", (3,))] + ckpt.layout[1:]
    with pytest.raises(CheckpointError, match="different network"):
        checkpoint.load(path, expected_layout=other_layout)
    torch.save({"format": "something else"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an aec_dist checkpoint"):
        checkpoint.load(tmp_path / "other.pt")
    bad = Checkpoint(**{**ckpt.__dict__, "weights": np.full_like(ckpt.weights, np.nan)})
    with pytest.raises(CheckpointError, match="non-finite"):
        checkpoint.load(checkpoint.save(bad, tmp_path / "nan.pt"))


def test_the_averaged_weights_round_trip_and_are_checked(tmp_path, ckpt):
    assert checkpoint.load(checkpoint.save(ckpt, tmp_path / "plain.pt")).averaged is None  # none kept: none back
    averaged = (ckpt.weights * 0.5).astype(np.float32)
    path = checkpoint.save(Checkpoint(**{**ckpt.__dict__, "averaged": averaged}), tmp_path / "checkpoint.pt")
    back = checkpoint.load(path)
    np.testing.assert_array_equal(back.averaged, averaged)
    np.testing.assert_array_equal(back.weights, ckpt.weights)
    payload = torch.load(path, weights_only=True)
    payload["averaged"][5] += 1.0
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="averaged weights"):
        checkpoint.load(path)


def test_the_replay_buffers_and_streams_round_trip_and_are_checked(tmp_path, ckpt):
    from aec_dist.learner.replay import ReplayBuffer

    rng = np.random.default_rng(1)
    buffer = ReplayBuffer(20)
    for _ in range(3):  # 30 transitions into 20 slots: wrapped, the next slot is 10
        buffer.add(rng.integers(0, 256, (10, 2, 12, 32, 32), dtype=np.uint8), rng.integers(0, 9, (10, 3)),
                   rng.standard_normal((10, 3)).astype(np.float32))
    streams = {"rng": np.random.default_rng(7).bit_generator.state, "seeded": True}
    path = checkpoint.save(Checkpoint(**{**ckpt.__dict__, "replay": {3: buffer.state()}, "streams": streams}),
                           tmp_path / "checkpoint.pt")
    back = checkpoint.load(path)
    assert back.streams == streams and sorted(back.replay) == [3]
    restored = ReplayBuffer(20)
    restored.load_state(back.replay[3])
    expected, got = buffer.sample(np.random.default_rng(2), 16), restored.sample(np.random.default_rng(2), 16)
    for key, value in expected.items():  # the same slots: the same batches
        np.testing.assert_array_equal(got[key], value)
    assert restored._next == 10 and len(restored) == 20
    payload = torch.load(path, weights_only=True)
    payload["replay"]["3"]["magno"][0, 0, 0, 0, 0] += 1
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="replay buffers"):
        checkpoint.load(path)
    with pytest.raises(ValueError, match="does not fit"):
        ReplayBuffer(10).load_state(buffer.state())

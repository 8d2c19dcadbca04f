"""Checkpoints: weights + Adam state + counters + config, written atomically, loaded with
validation. A corrupt, truncated or mismatched file is a CheckpointError naming why.

Format: a torch zip file (loaded with weights_only=True, so loading runs no pickled
code) holding tensors and plain values, plus a SHA-256 of the tensors' bytes, checked
on load (torch's zip reader does not check its records' contents). Optional parts have
their own digest, so a reader that predates them checks the rest alike: the averaged
weights, the replay buffers (per worker, as ReplayBuffer.state() gives them) and the
random streams' states (JSON: numpy's 128-bit PCG64 states are plain ints there).
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from aec_dist.config import Config, ConfigError

FORMAT = "aec_dist-checkpoint"
FORMAT_VERSION = 1
FILE_NAME = "checkpoint.pt"


class CheckpointError(ValueError):
    """A checkpoint cannot be used."""


@dataclass
class Checkpoint:
    config: Config
    version: int
    """Weight version: the number of updates applied."""
    weights: np.ndarray
    """Flat float32 parameters in the layout order."""
    adam: dict[str, Any]
    """Adam.state_dict(): step, exp_avg, exp_avg_sq."""
    layout: list[tuple[str, tuple[int, ...]]]
    counters: dict[str, int] = field(default_factory=dict)
    """episodes, updates_applied, updates_dropped, ... (whatever the trainer counts)."""
    run_id: str = ""
    """The run that wrote it (a restarted parameter server reloads only its own run's)."""
    averaged: np.ndarray | None = None
    """The Polyak-averaged weights of the tested policy (--ema-decay); None without."""
    replay: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    """Each worker's replay buffer (ReplayBuffer.state(): its slots as they are), by worker
    index (the single-process trainer is worker 0): learning state, as Adam's moments are."""
    streams: dict[str, Any] = field(default_factory=dict)
    """The random streams' states where they can be restored exactly (the single-process
    trainer's: its generator, the environment's, the crop on the screen); JSON-able."""
    filled: list[str] = field(default_factory=list)
    """The config fields the stored config lacked (written before they existed): filled with
    the values that reproduce its old behaviour (Config.from_stored)."""

    def tested_weights(self, raw: bool = False) -> tuple[np.ndarray, str]:
        """(weights, "averaged" or "raw"): the tested policy's (the averaged ones where the
        run kept them), or with raw the raw ones, which act and compute the rewards."""
        return (self.weights, "raw") if raw or self.averaged is None else (self.averaged, "averaged")


def _digest(tensors: list[torch.Tensor]) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.contiguous().numpy())  # the buffer itself: no copy of a replay's ~25 MB per worker
    return h.hexdigest()


def save(ckpt: Checkpoint, path: str | Path) -> Path:
    """Write to a temporary file in the same folder, fsync, then rename over `path`:
    a crash mid-write leaves the previous checkpoint intact."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    weights = torch.from_numpy(np.ascontiguousarray(ckpt.weights, dtype=np.float32))
    m, v = ckpt.adam["exp_avg"], ckpt.adam["exp_avg_sq"]
    payload = {
        "format": FORMAT, "format_version": FORMAT_VERSION,
        "config": ckpt.config.persistable(), "version": int(ckpt.version),
        "weights": weights, "adam_step": int(ckpt.adam["step"]), "adam_exp_avg": m, "adam_exp_avg_sq": v,
        "layout": [[name, list(shape)] for name, shape in ckpt.layout],
        "counters": {k: int(v) for k, v in ckpt.counters.items()}, "run_id": str(ckpt.run_id),
        "sha256": _digest([weights, m, v]),
    }
    if ckpt.averaged is not None:  # its own digest: a reader that predates it checks the rest alike
        averaged = torch.from_numpy(np.ascontiguousarray(ckpt.averaged, dtype=np.float32))
        payload.update(averaged=averaged, averaged_sha256=_digest([averaged]))
    if ckpt.replay:
        replay = {str(w): {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state.items()}
                  for w, state in sorted(ckpt.replay.items())}
        payload.update(replay=replay, replay_sha256=_digest(_replay_tensors(replay)))
    if ckpt.streams:
        payload["streams"] = json.dumps(ckpt.streams)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            torch.save(payload, f)  # into the file itself: no second copy of the replay buffers in memory
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)  # the rename itself survives a power loss
        finally:
            os.close(directory)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _replay_tensors(replay: dict) -> list[torch.Tensor]:
    return [t for _, state in sorted(replay.items()) for _, t in sorted(state.items())]


def resolve(path: str | Path) -> Path:
    """A checkpoint file, or a run directory holding one."""
    path = Path(path)
    if path.is_dir():
        path = path / FILE_NAME
    if not path.is_file():
        raise CheckpointError(f"no checkpoint at {path}")
    return path


def check_layout(layout: list, expected_layout: list, path: str | Path) -> None:
    """Raises CheckpointError when a checkpoint's tensors are not this network's."""
    if list(layout) != list(expected_layout):
        n = sum(int(np.prod(s)) for _, s in layout)
        raise CheckpointError(f"{path} was written by a different network "
                              f"({len(layout)} tensors, {n} parameters) than this one")


def load(path: str | Path, expected_layout: list[tuple[str, tuple[int, ...]]] | None = None) -> Checkpoint:
    path = resolve(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several kinds for truncated/garbled zips
        raise CheckpointError(f"{path} is not a readable checkpoint (corrupt or truncated): {e}") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not an aec_dist checkpoint")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} has format version {payload.get('format_version')}, "
                              f"this aec_dist reads {FORMAT_VERSION}")
    try:
        weights, m, v = payload["weights"], payload["adam_exp_avg"], payload["adam_exp_avg_sq"]
        layout = [(str(name), tuple(int(s) for s in shape)) for name, shape in payload["layout"]]
        version, step, counters = int(payload["version"]), int(payload["adam_step"]), dict(payload["counters"])
        run_id = str(payload.get("run_id", ""))
        digest = payload["sha256"]
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path} is missing or has malformed fields: {e}") from e
    if _digest([weights, m, v]) != digest:
        raise CheckpointError(f"{path} is corrupt: its tensors do not match their checksum")
    n = sum(int(np.prod(s)) for _, s in layout)
    if weights.dtype != torch.float32 or weights.shape != (n,) or m.shape != (n,) or v.shape != (n,):
        raise CheckpointError(f"{path}: tensor shapes do not match its layout ({n} parameters)")
    if expected_layout is not None:
        check_layout(layout, expected_layout, path)
    if not torch.isfinite(weights).all():
        raise CheckpointError(f"{path} holds non-finite weights")
    averaged = payload.get("averaged")
    if averaged is not None:
        if (not isinstance(averaged, torch.Tensor) or averaged.dtype != torch.float32 or averaged.shape != (n,)
                or _digest([averaged]) != payload.get("averaged_sha256")):
            raise CheckpointError(f"{path} is corrupt: its averaged weights do not match their shape or checksum")
        averaged = averaged.numpy().copy()
    replay = payload.get("replay") or {}
    try:
        if replay and _digest(_replay_tensors(replay)) != payload.get("replay_sha256"):
            raise ValueError("checksum")
        replay = {int(w): {k: t.numpy().copy() for k, t in state.items()} for w, state in replay.items()}
        streams = json.loads(payload.get("streams") or "{}")
    except (AttributeError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path} is corrupt: its replay buffers or random streams do not match their checksum "
                              f"or format ({e})") from e
    try:
        config, filled = Config.from_stored(payload["config"], source=str(path))
    except (ConfigError, TypeError) as e:
        raise CheckpointError(f"{path} has an invalid config: {e}") from e
    return Checkpoint(config=config, version=version, weights=weights.numpy().copy(),
                      adam={"step": step, "exp_avg": m, "exp_avg_sq": v}, layout=layout,
                      counters={k: int(c) for k, c in counters.items()}, run_id=run_id, averaged=averaged,
                      replay=replay, streams=streams, filled=filled)

"""The wire between the parameter server and its clients (simulator workers, evaluators):
a gradient on its way in, the weights on their way back, named by version.

Clients import this module alone: nothing here runs only in the server.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import ray

from aec_dist.interfaces import WeightsTag

FETCH_LOST = (ray.exceptions.ObjectLostError, ray.exceptions.RayActorError)
"""What a weights fetch meets when their owner is gone: the server died with its node (the
object is lost), or a weight shard died (its actor). The restarted server publishes again."""


def encode_gradient(gradient: np.ndarray, wire: str) -> np.ndarray:
    """A worker's float32 gradient for the wire: unchanged, or rounded to bfloat16 (to
    nearest even, by torch) and sent as its uint16 bit patterns: 2.3 MB instead of 4.5."""
    if wire == "fp32":
        return gradient
    import torch

    return torch.from_numpy(gradient).to(torch.bfloat16).view(torch.int16).numpy().view(np.uint16)


def decode_gradient(gradient: Any, wire: str, shape: tuple) -> np.ndarray | None:
    """A push's gradient as float32, or None if it is not what the wire format says:
    "fp32": float32 of the network's size; "bf16": uint16 bfloat16 bit patterns (the top
    half of each float32, see encode_gradient)."""
    dtype = np.float32 if wire == "fp32" else np.uint16
    if not (isinstance(gradient, np.ndarray) and gradient.dtype == dtype and gradient.shape == shape):
        return None
    if wire == "fp32":
        return gradient
    return (gradient.astype(np.uint32) << 16).view(np.float32)


def fetch_weights(refs: list) -> np.ndarray:
    """The flat weights behind a `latest()` reply: one Weights object (one server), or
    each shard's (version, span) in order, joined."""
    parts = ray.get(refs)
    if len(parts) == 1 and not isinstance(parts[0], tuple):
        return parts[0].flat
    return np.concatenate([span for _, span in parts])


class WeightsClient:
    """A process's copy of the weights, refreshed by version (after Acme's VariableClient):
    `update` loads the weights behind a tag only when they are newer than the ones held,
    or come from a new server incarnation (a restarted server numbers versions anew)."""

    def __init__(self, net):
        self.net = net
        self.tag: WeightsTag | None = None

    def update(self, tag: WeightsTag, refs: list) -> str:
        """"held" (nothing newer), "adopted", "restarted" (adopted from a new incarnation:
        the caller introduces itself to the new server) or "unavailable" (their owner died:
        the weights held stay until the restarted server's next reply)."""
        restarted = self.tag is not None and tag.incarnation != self.tag.incarnation
        if not (self.tag is None or restarted or tag.version > self.tag.version):
            return "held"
        try:
            self.net.set_flat(fetch_weights(refs))
        except FETCH_LOST:
            return "unavailable"
        self.tag = tag
        return "restarted" if restarted else "adopted"

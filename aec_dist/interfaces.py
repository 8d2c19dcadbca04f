"""The few contracts between the parts of a run (after Acme's interfaces module).

A simulator worker plays episodes with the newest weights it holds, computes gradients
on its own replay buffer and pushes them, with the transitions and the weight version
they came from, to the parameter server; the server's reply tells it the newest
version and where to fetch it. Weights are named by (incarnation, version): a
parameter server restarted from a checkpoint starts a new incarnation, so version
numbers it issues again can never be mistaken for the lost ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class WeightsTag:
    incarnation: str
    version: int


@dataclass
class Push:
    """What a worker sends after each episode."""

    worker: int
    base: WeightsTag
    """The weights the episode was played and the gradient computed with."""
    gradient: np.ndarray | None
    """The flat layout of AECNet: float32, or with --wire bf16 its bfloat16 bits as uint16;
    None in learner mode (the server computes the update)."""
    magno: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    """The episode's transitions (mirrored by the server so a restarted worker keeps its
    buffer; in learner mode, the learner's own replay buffer for that worker)."""
    summary: dict[str, float] = field(default_factory=dict)
    """The episode's numbers for monitoring: errors/, rewards/, losses/, perf/."""
    batch: tuple[np.ndarray, np.ndarray] | None = None
    """Learner mode: the batch the worker drew from its own seeded stream, as
    ReplayBuffer.draw gives it (distinct slots, counts), after adding this episode."""
    sent_at: float = 0.0
    """Unix time the worker sent it (the server reports how long pushes wait)."""
    gradient_refs: list | None = None
    """With --shards K > 1 (gradient None): the gradient's K span slices, each an ObjectRef
    in the worker's object store, in span order (each shard fetches its own)."""
    gradient_max: float = 0.0
    """With --shards K > 1: the gradient's largest magnitude (NaN or inf if not finite),
    for the server's checks, which no longer see the gradient itself."""


@dataclass
class PushReply:
    applied: bool
    reason: str
    """"applied", or why not: "stale", "nonfinite", "too_large" (an entry above
    --max-gradient), "restart" (older incarnation), "budget", "malformed" (not a float32
    vector of the network's size)."""
    latest: WeightsTag
    weights_ref: list
    """[ObjectRef of Weights] for `latest`, wrapped in a list so Ray passes the reference;
    empty unless max_staleness is 0 (only the synchronous worker adopts the reply's weights:
    the others ask for the newest at the top of their loop)."""
    stop: bool
    """Leave the loop: the run is over (episode budget reached, stop requested) or this
    worker was removed by a resize."""
    perturbation: int = -1
    """The index of the --perturb change in force at the server's episode count (-1: none)."""


class WeightSource(Protocol):
    def latest(self) -> tuple[WeightsTag, list]: ...


class GradientSink(Protocol):
    def push(self, push: Push) -> PushReply: ...


STAT_SUFFIXES = {"mean": "", "mean_4start": "_4start", "median": "_median", "within_1": "_within1",
                 "ci_lo": "_ci_lo", "ci_hi": "_ci_hi"}
"""A test's statistics per joint (learner/evaluation.summarise) as named in the log and the
status: errors/test_pan, errors/test_pan_4start, ..., errors/test_pan_ci_hi (and with the
prefixes large_test, test_raw, large_test_raw)."""

Status = dict[str, Any]
"""ParameterServer.status(): plain data, the same fields the gRPC GetStatus returns."""

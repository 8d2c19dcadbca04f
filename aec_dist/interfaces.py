"""The few contracts between the parts of a run (after Acme's interfaces module).

A simulator worker plays episodes with the newest weights it holds, computes gradients
on its own replay buffer and pushes them, with the transitions and the weight version
they came from, to the parameter server; the server's reply tells it the newest
version and where to fetch it. Weights are named by (incarnation, version): a
parameter server restarted from a checkpoint starts a new incarnation, so version
numbers it issues again can never be mistaken for the lost ones.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np


class DropReason(enum.StrEnum):
    """Why the parameter server did not apply a push (its value is what logs, metrics and the
    status name it by)."""

    STALE = "stale"
    """Computed on weights more than the staleness bound behind."""
    NONFINITE = "nonfinite"
    TOO_LARGE = "too_large"
    """An entry above --max-gradient."""
    RESTART = "restart"
    """Computed on weights of an earlier server incarnation."""
    BUDGET = "budget"
    """The run has its episodes, or was asked to stop."""
    MALFORMED = "malformed"
    """Not what the wire format says (a float32 vector of the network's size, the shards' slices,
    a learner-mode draw from the worker's buffer)."""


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
    summary: dict[str, Any] = field(default_factory=dict)
    """The episode's numbers for monitoring: errors/, rewards/, losses/, perf/, episode/ (its crop a string)."""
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
    reason: DropReason | Literal["applied"]
    """"applied", or why not (a DropReason: a str, so it compares and prints as its value)."""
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


@dataclass
class LogRecord:
    """One line of a run's metrics.jsonl, at the episode count `step`."""

    step: int
    values: dict[str, Any]


@dataclass
class PushRecord(LogRecord):
    """What the parameter server records of one push, off the gradient path."""

    worker: int = 0
    reason: str = "applied"
    """"applied", or a DropReason."""
    staleness: int = 0
    version: int = 0
    summary: dict[str, Any] = field(default_factory=dict)
    """The worker's numbers for the episode (Push.summary) and the learner's losses."""
    rates: dict[str, float] = field(default_factory=dict)
    workers: int = 0
    bound: int = 0
    perturbation: int = -1
    checkpoint: Any = None
    """A snapshot of the state at this push (every checkpoint_every updates), saved once the
    log holds this record: a checkpoint is never ahead of the log."""

    @property
    def applied(self) -> bool:
        return self.reason == "applied"


@dataclass
class TestRecord(LogRecord):
    """A test's line (or a --perturb change's, with no stats and runs)."""

    large: bool = False
    stats: dict[str, dict] | None = None
    """A periodic test's statistics per joint (evaluation.summarise): the Ray metrics' gauges."""
    runs: dict[str, Any] | None = None
    """Every run's error, for tests.jsonl."""


CURVE_BLOCK = 50
"""Training numbers (losses, rewards, errors at episode end) enter every curve as means over
blocks of this many applied episodes: the server's history, the report and the sweep."""

STAT_SUFFIXES = {"mean": "", "mean_4start": "_4start", "median": "_median", "within_1": "_within1",
                 "ci_lo": "_ci_lo", "ci_hi": "_ci_hi"}
"""A test's statistics per joint (learner/evaluation.summarise) as named in the log and the
status: errors/test_pan, errors/test_pan_4start, ..., errors/test_pan_ci_hi (and with the
prefixes large_test, test_raw, large_test_raw)."""

# --- the status: the shape of the gRPC Status message (protos/aec_dist/v1/status.proto) ---
@dataclass
class WorkerStatus:
    index: int
    state: str = "running"
    """running, lost (no heartbeat for 60 s), stopped (its last reply said stop), removed (by a resize)."""
    node_id: str = ""
    pid: int = 0
    episodes: int = 0
    last_staleness: int = 0
    last_heartbeat: float = 0.0
    heartbeat_age_s: float = 0.0
    restarts: int = 0
    last_loss: str = ""
    """Why it was last lost, if ever (kept after it is back)."""
    restored_transitions: int = 0
    """Transitions its mirror held when it (re)registered (not in the proto)."""


@dataclass
class Throughput:
    episodes_per_s: float = 0.0
    updates_per_s: float = 0.0


@dataclass
class Staleness:
    mean: float = 0.0
    max: int = 0
    bound: int = 0
    histogram: dict[int, int] = field(default_factory=dict)
    """staleness -> applied gradients (the proto's `buckets`, and its deprecated map)."""


@dataclass
class JointTest:
    mean: float = 0.0
    mean_4start: float = 0.0
    median: float = 0.0
    within_1: float = 0.0
    ci_lo: float = 0.0
    ci_hi: float = 0.0


@dataclass
class TestErrors:
    available: bool = False
    pan: float = 0.0
    tilt: float = 0.0
    vergence: float = 0.0
    episode: int = 0
    version: int = 0
    joints: dict[str, JointTest] = field(default_factory=dict)
    stimuli: int = 0
    weights: str = ""
    raw: dict[str, JointTest] = field(default_factory=dict)

    @classmethod
    def from_record(cls, record: dict | None, prefix: str = "test") -> TestErrors:
        """A test's record of the log (prefix "large_test" for a large one); records written
        before 2026-12-18 have the means only."""
        if not record:
            return cls()
        joints = ("pan", "tilt", "vergence")
        stats = {name: {j: JointTest(**{k: float(record[f"errors/{name}_{j}{s}"]) for k, s in STAT_SUFFIXES.items()})
                        for j in joints if f"errors/{name}_{j}_ci_lo" in record} for name in (prefix, f"{prefix}_raw")}
        return cls(available=True, episode=int(record["step"]), version=int(record.get("eval/version", 0)),
                   stimuli=int(record.get("eval/stimuli", 0)), weights=str(record.get("eval/weights", "raw")),
                   joints=stats[prefix], raw=stats[f"{prefix}_raw"],
                   **{j: float(record[f"errors/{prefix}_{j}"]) for j in joints})


@dataclass
class CheckpointInfo:
    path: str = ""
    version: int = 0
    time: float = 0.0
    """Unix time it was written (0: none yet)."""
    error: str = ""
    """Why the latest attempt failed, if it did (path and version: the last one written)."""
    stored: str = ""
    """The --storage URI it was copied to (not in the proto)."""


@dataclass
class Status:
    """A run's status: the fields of the gRPC Status message, by the same names (to_proto maps
    them one to one), and a few the launcher reads that the proto does not carry. The
    parameter server fills what it knows; the launcher adds run_id's state and config."""

    run_id: str = ""
    state: str = "starting"
    """starting, running, stopping, done, stopped, failed (the server's own: running, stopping, done)."""
    config: dict[str, Any] = field(default_factory=dict)
    weight_version: int = 0
    updates_applied: int = 0
    updates_dropped: dict[str, int] = field(default_factory=dict)
    episodes: int = 0
    episodes_target: int = 0
    workers: dict[int, WorkerStatus] = field(default_factory=dict)
    throughput: Throughput = field(default_factory=Throughput)
    latest: dict[str, float] = field(default_factory=dict)
    latest_test: TestErrors = field(default_factory=TestErrors)
    staleness: Staleness = field(default_factory=Staleness)
    last_checkpoint: CheckpointInfo = field(default_factory=CheckpointInfo)
    updated_at: float = 0.0
    server_incarnation: str = ""
    server_restarts: int = 0
    stop_reason: str = ""
    server_node_id: str = ""
    server_pid: int = 0
    error: str = ""
    workers_target: int = 0
    writer_backlog: int = 0
    push_backlog: float = 0.0
    mode: str = ""
    perturbation: str = ""
    perturbation_since: int = 0
    learner_device: str = ""
    shard_versions: list[int] = field(default_factory=list)
    latest_large_test: TestErrors = field(default_factory=TestErrors)
    writer_error: str = ""
    storage_error: str = ""
    # --- not in the proto: for the launcher and tests ---
    perturbation_index: int = -1
    counters: dict[str, int] = field(default_factory=dict)
    """episodes, updates_applied, dropped_<reason>, restarts: as checkpoints keep them."""
    shards: list[dict[str, Any]] = field(default_factory=list)
    """With --shards: each shard's span, version and pid."""
    storage_lost: str = ""
    """Why --storage is no longer this run's (another launch took it over): the run stops."""
    view_error: str = ""
    """The last failure of a view of the log (TensorBoard, Ray metrics, tests.jsonl, a log sync):
    the run goes on, the log itself is whole."""
    restored_from: str = ""
    restored_version: int = 0
    """The version this server incarnation started from (its checkpoint's; 0 without one)."""
    log_gap: int = 0
    """Episodes a restored checkpoint holds that its log lost."""
    started: float = 0.0

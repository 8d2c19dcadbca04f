from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class GetStatusRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class WatchStatusRequest(_message.Message):
    __slots__ = ("interval_s",)
    INTERVAL_S_FIELD_NUMBER: _ClassVar[int]
    interval_s: float
    def __init__(self, interval_s: _Optional[float] = ...) -> None: ...

class Status(_message.Message):
    __slots__ = ("run_id", "state", "config", "weight_version", "updates_applied", "updates_dropped", "episodes", "episodes_target", "workers", "throughput", "latest", "latest_test", "staleness", "last_checkpoint", "updated_at", "server_incarnation", "server_restarts", "stop_reason", "server_node_id", "server_pid", "error", "workers_target", "writer_backlog", "push_backlog", "mode", "perturbation", "perturbation_since", "learner_device", "shard_versions", "latest_large_test", "writer_error", "storage_error", "view_error")
    class ConfigEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: str
        def __init__(self, key: _Optional[str] = ..., value: _Optional[str] = ...) -> None: ...
    class UpdatesDroppedEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: int
        def __init__(self, key: _Optional[str] = ..., value: _Optional[int] = ...) -> None: ...
    class LatestEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    RUN_ID_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    CONFIG_FIELD_NUMBER: _ClassVar[int]
    WEIGHT_VERSION_FIELD_NUMBER: _ClassVar[int]
    UPDATES_APPLIED_FIELD_NUMBER: _ClassVar[int]
    UPDATES_DROPPED_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    EPISODES_TARGET_FIELD_NUMBER: _ClassVar[int]
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    THROUGHPUT_FIELD_NUMBER: _ClassVar[int]
    LATEST_FIELD_NUMBER: _ClassVar[int]
    LATEST_TEST_FIELD_NUMBER: _ClassVar[int]
    STALENESS_FIELD_NUMBER: _ClassVar[int]
    LAST_CHECKPOINT_FIELD_NUMBER: _ClassVar[int]
    UPDATED_AT_FIELD_NUMBER: _ClassVar[int]
    SERVER_INCARNATION_FIELD_NUMBER: _ClassVar[int]
    SERVER_RESTARTS_FIELD_NUMBER: _ClassVar[int]
    STOP_REASON_FIELD_NUMBER: _ClassVar[int]
    SERVER_NODE_ID_FIELD_NUMBER: _ClassVar[int]
    SERVER_PID_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    WORKERS_TARGET_FIELD_NUMBER: _ClassVar[int]
    WRITER_BACKLOG_FIELD_NUMBER: _ClassVar[int]
    PUSH_BACKLOG_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    PERTURBATION_FIELD_NUMBER: _ClassVar[int]
    PERTURBATION_SINCE_FIELD_NUMBER: _ClassVar[int]
    LEARNER_DEVICE_FIELD_NUMBER: _ClassVar[int]
    SHARD_VERSIONS_FIELD_NUMBER: _ClassVar[int]
    LATEST_LARGE_TEST_FIELD_NUMBER: _ClassVar[int]
    WRITER_ERROR_FIELD_NUMBER: _ClassVar[int]
    STORAGE_ERROR_FIELD_NUMBER: _ClassVar[int]
    VIEW_ERROR_FIELD_NUMBER: _ClassVar[int]
    run_id: str
    state: str
    config: _containers.ScalarMap[str, str]
    weight_version: int
    updates_applied: int
    updates_dropped: _containers.ScalarMap[str, int]
    episodes: int
    episodes_target: int
    workers: _containers.RepeatedCompositeFieldContainer[WorkerStatus]
    throughput: Throughput
    latest: _containers.ScalarMap[str, float]
    latest_test: TestErrors
    staleness: Staleness
    last_checkpoint: CheckpointInfo
    updated_at: float
    server_incarnation: str
    server_restarts: int
    stop_reason: str
    server_node_id: str
    server_pid: int
    error: str
    workers_target: int
    writer_backlog: int
    push_backlog: float
    mode: str
    perturbation: str
    perturbation_since: int
    learner_device: str
    shard_versions: _containers.RepeatedScalarFieldContainer[int]
    latest_large_test: TestErrors
    writer_error: str
    storage_error: str
    view_error: str
    def __init__(self, run_id: _Optional[str] = ..., state: _Optional[str] = ..., config: _Optional[_Mapping[str, str]] = ..., weight_version: _Optional[int] = ..., updates_applied: _Optional[int] = ..., updates_dropped: _Optional[_Mapping[str, int]] = ..., episodes: _Optional[int] = ..., episodes_target: _Optional[int] = ..., workers: _Optional[_Iterable[_Union[WorkerStatus, _Mapping]]] = ..., throughput: _Optional[_Union[Throughput, _Mapping]] = ..., latest: _Optional[_Mapping[str, float]] = ..., latest_test: _Optional[_Union[TestErrors, _Mapping]] = ..., staleness: _Optional[_Union[Staleness, _Mapping]] = ..., last_checkpoint: _Optional[_Union[CheckpointInfo, _Mapping]] = ..., updated_at: _Optional[float] = ..., server_incarnation: _Optional[str] = ..., server_restarts: _Optional[int] = ..., stop_reason: _Optional[str] = ..., server_node_id: _Optional[str] = ..., server_pid: _Optional[int] = ..., error: _Optional[str] = ..., workers_target: _Optional[int] = ..., writer_backlog: _Optional[int] = ..., push_backlog: _Optional[float] = ..., mode: _Optional[str] = ..., perturbation: _Optional[str] = ..., perturbation_since: _Optional[int] = ..., learner_device: _Optional[str] = ..., shard_versions: _Optional[_Iterable[int]] = ..., latest_large_test: _Optional[_Union[TestErrors, _Mapping]] = ..., writer_error: _Optional[str] = ..., storage_error: _Optional[str] = ..., view_error: _Optional[str] = ...) -> None: ...

class WorkerStatus(_message.Message):
    __slots__ = ("index", "state", "node_id", "pid", "episodes", "last_staleness", "last_heartbeat", "heartbeat_age_s", "restarts", "last_loss")
    INDEX_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    NODE_ID_FIELD_NUMBER: _ClassVar[int]
    PID_FIELD_NUMBER: _ClassVar[int]
    EPISODES_FIELD_NUMBER: _ClassVar[int]
    LAST_STALENESS_FIELD_NUMBER: _ClassVar[int]
    LAST_HEARTBEAT_FIELD_NUMBER: _ClassVar[int]
    HEARTBEAT_AGE_S_FIELD_NUMBER: _ClassVar[int]
    RESTARTS_FIELD_NUMBER: _ClassVar[int]
    LAST_LOSS_FIELD_NUMBER: _ClassVar[int]
    index: int
    state: str
    node_id: str
    pid: int
    episodes: int
    last_staleness: int
    last_heartbeat: float
    heartbeat_age_s: float
    restarts: int
    last_loss: str
    def __init__(self, index: _Optional[int] = ..., state: _Optional[str] = ..., node_id: _Optional[str] = ..., pid: _Optional[int] = ..., episodes: _Optional[int] = ..., last_staleness: _Optional[int] = ..., last_heartbeat: _Optional[float] = ..., heartbeat_age_s: _Optional[float] = ..., restarts: _Optional[int] = ..., last_loss: _Optional[str] = ...) -> None: ...

class Throughput(_message.Message):
    __slots__ = ("episodes_per_s", "updates_per_s")
    EPISODES_PER_S_FIELD_NUMBER: _ClassVar[int]
    UPDATES_PER_S_FIELD_NUMBER: _ClassVar[int]
    episodes_per_s: float
    updates_per_s: float
    def __init__(self, episodes_per_s: _Optional[float] = ..., updates_per_s: _Optional[float] = ...) -> None: ...

class Staleness(_message.Message):
    __slots__ = ("mean", "max", "bound", "histogram", "buckets")
    class HistogramEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: int
        value: int
        def __init__(self, key: _Optional[int] = ..., value: _Optional[int] = ...) -> None: ...
    MEAN_FIELD_NUMBER: _ClassVar[int]
    MAX_FIELD_NUMBER: _ClassVar[int]
    BOUND_FIELD_NUMBER: _ClassVar[int]
    HISTOGRAM_FIELD_NUMBER: _ClassVar[int]
    BUCKETS_FIELD_NUMBER: _ClassVar[int]
    mean: float
    max: int
    bound: int
    histogram: _containers.ScalarMap[int, int]
    buckets: _containers.RepeatedCompositeFieldContainer[StalenessBucket]
    def __init__(self, mean: _Optional[float] = ..., max: _Optional[int] = ..., bound: _Optional[int] = ..., histogram: _Optional[_Mapping[int, int]] = ..., buckets: _Optional[_Iterable[_Union[StalenessBucket, _Mapping]]] = ...) -> None: ...

class StalenessBucket(_message.Message):
    __slots__ = ("staleness", "count")
    STALENESS_FIELD_NUMBER: _ClassVar[int]
    COUNT_FIELD_NUMBER: _ClassVar[int]
    staleness: int
    count: int
    def __init__(self, staleness: _Optional[int] = ..., count: _Optional[int] = ...) -> None: ...

class TestErrors(_message.Message):
    __slots__ = ("available", "pan", "tilt", "vergence", "episode", "version", "joints", "stimuli", "weights", "raw")
    class JointsEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: JointTest
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[JointTest, _Mapping]] = ...) -> None: ...
    class RawEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: JointTest
        def __init__(self, key: _Optional[str] = ..., value: _Optional[_Union[JointTest, _Mapping]] = ...) -> None: ...
    AVAILABLE_FIELD_NUMBER: _ClassVar[int]
    PAN_FIELD_NUMBER: _ClassVar[int]
    TILT_FIELD_NUMBER: _ClassVar[int]
    VERGENCE_FIELD_NUMBER: _ClassVar[int]
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    STIMULI_FIELD_NUMBER: _ClassVar[int]
    WEIGHTS_FIELD_NUMBER: _ClassVar[int]
    RAW_FIELD_NUMBER: _ClassVar[int]
    available: bool
    pan: float
    tilt: float
    vergence: float
    episode: int
    version: int
    joints: _containers.MessageMap[str, JointTest]
    stimuli: int
    weights: str
    raw: _containers.MessageMap[str, JointTest]
    def __init__(self, available: _Optional[bool] = ..., pan: _Optional[float] = ..., tilt: _Optional[float] = ..., vergence: _Optional[float] = ..., episode: _Optional[int] = ..., version: _Optional[int] = ..., joints: _Optional[_Mapping[str, JointTest]] = ..., stimuli: _Optional[int] = ..., weights: _Optional[str] = ..., raw: _Optional[_Mapping[str, JointTest]] = ...) -> None: ...

class JointTest(_message.Message):
    __slots__ = ("mean", "mean_4start", "median", "within_1", "ci_lo", "ci_hi")
    MEAN_FIELD_NUMBER: _ClassVar[int]
    MEAN_4START_FIELD_NUMBER: _ClassVar[int]
    MEDIAN_FIELD_NUMBER: _ClassVar[int]
    WITHIN_1_FIELD_NUMBER: _ClassVar[int]
    CI_LO_FIELD_NUMBER: _ClassVar[int]
    CI_HI_FIELD_NUMBER: _ClassVar[int]
    mean: float
    mean_4start: float
    median: float
    within_1: float
    ci_lo: float
    ci_hi: float
    def __init__(self, mean: _Optional[float] = ..., mean_4start: _Optional[float] = ..., median: _Optional[float] = ..., within_1: _Optional[float] = ..., ci_lo: _Optional[float] = ..., ci_hi: _Optional[float] = ...) -> None: ...

class GetHistoryRequest(_message.Message):
    __slots__ = ("max_points",)
    MAX_POINTS_FIELD_NUMBER: _ClassVar[int]
    max_points: int
    def __init__(self, max_points: _Optional[int] = ...) -> None: ...

class LossPoint(_message.Message):
    __slots__ = ("episode", "values")
    class ValuesEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    EPISODE_FIELD_NUMBER: _ClassVar[int]
    VALUES_FIELD_NUMBER: _ClassVar[int]
    episode: int
    values: _containers.ScalarMap[str, float]
    def __init__(self, episode: _Optional[int] = ..., values: _Optional[_Mapping[str, float]] = ...) -> None: ...

class History(_message.Message):
    __slots__ = ("tests", "losses")
    TESTS_FIELD_NUMBER: _ClassVar[int]
    LOSSES_FIELD_NUMBER: _ClassVar[int]
    tests: _containers.RepeatedCompositeFieldContainer[TestErrors]
    losses: _containers.RepeatedCompositeFieldContainer[LossPoint]
    def __init__(self, tests: _Optional[_Iterable[_Union[TestErrors, _Mapping]]] = ..., losses: _Optional[_Iterable[_Union[LossPoint, _Mapping]]] = ...) -> None: ...

class RequestCheckpointRequest(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class CheckpointInfo(_message.Message):
    __slots__ = ("path", "version", "time", "error")
    PATH_FIELD_NUMBER: _ClassVar[int]
    VERSION_FIELD_NUMBER: _ClassVar[int]
    TIME_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    path: str
    version: int
    time: float
    error: str
    def __init__(self, path: _Optional[str] = ..., version: _Optional[int] = ..., time: _Optional[float] = ..., error: _Optional[str] = ...) -> None: ...

class StopRunRequest(_message.Message):
    __slots__ = ("reason",)
    REASON_FIELD_NUMBER: _ClassVar[int]
    reason: str
    def __init__(self, reason: _Optional[str] = ...) -> None: ...

class StopRunResponse(_message.Message):
    __slots__ = ("accepted", "state")
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    STATE_FIELD_NUMBER: _ClassVar[int]
    accepted: bool
    state: str
    def __init__(self, accepted: _Optional[bool] = ..., state: _Optional[str] = ...) -> None: ...

class ResizeWorkersRequest(_message.Message):
    __slots__ = ("workers",)
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    workers: int
    def __init__(self, workers: _Optional[int] = ...) -> None: ...

class ResizeWorkersResponse(_message.Message):
    __slots__ = ("workers", "added", "removed", "staleness_bound")
    WORKERS_FIELD_NUMBER: _ClassVar[int]
    ADDED_FIELD_NUMBER: _ClassVar[int]
    REMOVED_FIELD_NUMBER: _ClassVar[int]
    STALENESS_BOUND_FIELD_NUMBER: _ClassVar[int]
    workers: int
    added: _containers.RepeatedScalarFieldContainer[int]
    removed: _containers.RepeatedScalarFieldContainer[int]
    staleness_bound: int
    def __init__(self, workers: _Optional[int] = ..., added: _Optional[_Iterable[int]] = ..., removed: _Optional[_Iterable[int]] = ..., staleness_bound: _Optional[int] = ...) -> None: ...

"""A run's Status as the gRPC message: the same field names, one to one, and what an open
read (without the token) does not see: the private config and the paths and URIs in its
error texts."""

from __future__ import annotations

import dataclasses
import re

from aec_dist.interfaces import Status, TestErrors
from aec_dist.v1 import status_pb2 as pb

PRIVATE_CONFIG = ("run_dir", "resume", "storage", "stimuli", "address", "grpc_token_file", "grpc_tls_cert",
                  "grpc_tls_key")
"""Config fields an open read does not show: where the run's files, copies and cluster are."""
PRIVATE_TEXT = ("storage_error", "writer_error", "view_error", "stop_reason", "error")
"""Status texts that can name the run's files or its storage: an open read gets them redacted."""
_URI = re.compile(r"\b[a-zA-Z][a-zA-Z0-9+.-]*://\S+")
_PATH = re.compile(r"(?<![\w.:/-])/(?:[^\s'\"(),;]+)")


def redact(text: str) -> str:
    """A status text with its URIs and absolute paths replaced by <uri> and <path> (an open read)."""
    return _PATH.sub("<path>", _URI.sub("<uri>", text))


def to_proto(status: Status, private: bool = True) -> pb.Status:
    """A run's Status as the gRPC message: the same field names, one to one; the nested
    messages from their dataclasses (the fields the proto lacks are left out). The token is
    never in it; private=False (an open read) leaves out PRIVATE_CONFIG too."""
    msg = pb.Status()
    for f in pb.Status.DESCRIPTOR.fields:
        value = getattr(status, f.name)
        if f.name == "config":
            msg.config.update({k: ("<set>" if v else "") if k == "grpc_token" or (k in PRIVATE_CONFIG and not private)
                               else str(v) for k, v in value.items()})
        elif f.name == "workers":
            msg.workers.extend(_message(pb.WorkerStatus, w) for _, w in sorted(value.items()))
        elif f.name == "staleness":
            msg.staleness.CopyFrom(_message(pb.Staleness, value, histogram={int(k): int(v) for k, v in
                                                                              value.histogram.items()}))
            msg.staleness.buckets.extend(pb.StalenessBucket(staleness=int(k), count=int(v))
                                         for k, v in sorted(value.histogram.items(), key=lambda kv: int(kv[0])))
        elif f.name in ("latest_test", "latest_large_test"):
            getattr(msg, f.name).CopyFrom(_test(value))
        elif f.name == "last_checkpoint" and not private:  # its path names the run directory
            msg.last_checkpoint.CopyFrom(_message(pb.CheckpointInfo, value, path="<set>" if value.path else "",
                                                  error=redact(value.error)))
        elif f.name in PRIVATE_TEXT and not private:
            setattr(msg, f.name, redact(value))
        elif f.message_type is not None and not f.is_repeated:
            getattr(msg, f.name).CopyFrom(_message(getattr(pb, f.message_type.name), value))
        elif f.message_type is not None:  # a map
            getattr(msg, f.name).update({k: v for k, v in value.items() if isinstance(v, (int, float, str))})
        elif f.is_repeated:
            getattr(msg, f.name).extend(value)
        else:
            setattr(msg, f.name, value)
    return msg


def _message(cls, value, **overrides):
    """A proto message from a dataclass of the same field names (those the message has)."""
    names = {f.name for f in cls.DESCRIPTOR.fields} - set(overrides)
    return cls(**{k: v for k, v in dataclasses.asdict(value).items() if k in names}, **overrides)


def _test(test: TestErrors) -> pb.TestErrors:
    return _message(pb.TestErrors, test, joints={j: _message(pb.JointTest, t) for j, t in test.joints.items()},
                    raw={j: _message(pb.JointTest, t) for j, t in test.raw.items()})


def change_key(status: Status) -> tuple:
    """What WatchStatus compares: the run's state, counts, tests, checkpoint and errors (not
    clocks and rolling means, which change with every poll)."""
    workers = tuple((i, w.state, w.episodes, w.restarts) for i, w in sorted(status.workers.items()))
    return (status.state, status.weight_version, status.episodes, str(status.updates_dropped), workers,
            status.latest_test.episode, status.latest_large_test.episode, status.stop_reason,
            status.last_checkpoint.version, status.last_checkpoint.error, status.writer_error, status.storage_error,
            status.error, status.workers_target, status.perturbation)

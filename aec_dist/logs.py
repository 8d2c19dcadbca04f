"""Loggers behind one interface: `write(values, step)`.

JSONL in the run directory is the source of truth (one object per line, with the
step and wall time); TensorBoard event files are a view of the same numbers, tags
grouped by prefix (`losses/...`, `errors/...`, `perf/...`).
"""

from __future__ import annotations

import json
import os
import threading
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol


class Logger(Protocol):
    def write(self, values: dict[str, Any], step: int) -> None: ...

    def close(self) -> None: ...


class LogWriteError(OSError):
    """A record could not be appended (a full disk, a file-size limit): nothing of it is in the file."""


class JsonlLogger:
    """Appends one line per record with one write call, locked (the parameter server writes
    from two threads). A failed write cuts the file back to its last whole line and raises
    LogWriteError: a crash or a full disk never leaves a torn record behind it."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._lock = threading.Lock()

    def write(self, values: dict[str, Any], step: int) -> None:
        # default=repr: a value JSON cannot encode is written as its repr, never drops the record
        line = (json.dumps({"step": step, "time": time.time(), **values}, allow_nan=True, default=repr) + "\n").encode()
        with self._lock:
            end = os.lseek(self._fd, 0, os.SEEK_END)
            try:
                written = os.write(self._fd, line)
                if written != len(line):
                    raise OSError(f"only {written} of {len(line)} bytes written")
            except OSError as e:
                try:
                    os.ftruncate(self._fd, end)
                except OSError:
                    pass
                raise LogWriteError(f"{self.path}: {e.strerror or e}") from e

    def sync(self) -> None:
        """The lines written so far on the disk (fsync): a checkpoint saved next is not ahead of
        the log even after an OS or node crash."""
        with self._lock:
            if self._fd >= 0:
                os.fsync(self._fd)

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1


class TensorBoardLogger:
    """Flushed by the writer's own thread every `flush_secs` (not once per write), and at
    close. purge_step: a run continued from a checkpoint hides the events of the steps
    from there on that an earlier incarnation wrote (TensorBoard's own mechanism)."""

    def __init__(self, log_dir: str | Path, flush_secs: float = 10.0, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(str(log_dir), flush_secs=flush_secs, purge_step=purge_step)

    def write(self, values: dict[str, Any], step: int) -> None:
        for tag, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and "/" in tag:
                self._writer.add_scalar(tag, value, step)

    def close(self) -> None:
        self._writer.close()


class WindowMeanLogger:
    """A lighter view: each number's mean over the records of every `seconds`, written
    at the window's last step (29 scalars per pushed episode cost the parameter server
    ~2 ms per push as separate TensorBoard events). The JSONL log keeps every record;
    `write_through` writes one record as it is (an evaluation, at the episode it tested)."""

    def __init__(self, inner: Logger, seconds: float = 2.0):
        self.inner, self.seconds = inner, seconds
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._step = 0
        self._started = 0.0

    def write(self, values: dict[str, Any], step: int) -> None:
        now = time.monotonic()
        if not self._counts:
            self._started = now
        for key, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and "/" in key:
                self._sums[key] = self._sums.get(key, 0.0) + value
                self._counts[key] = self._counts.get(key, 0) + 1
        self._step = step
        if now - self._started >= self.seconds:
            self.flush()

    def write_through(self, values: dict[str, Any], step: int) -> None:
        self.inner.write(values, step)

    def flush(self) -> None:
        if self._counts:
            self.inner.write({k: self._sums[k] / n for k, n in self._counts.items()}, self._step)
        self._sums, self._counts = {}, {}

    def close(self) -> None:
        self.flush()
        self.inner.close()


class MultiLogger:
    def __init__(self, *loggers: Logger):
        self.loggers = loggers

    def write(self, values: dict[str, Any], step: int) -> None:
        for logger in self.loggers:
            logger.write(values, step)

    def close(self) -> None:
        for logger in self.loggers:
            logger.close()


def run_logger(run_dir: str | Path, tensorboard: bool = True, name: str = "metrics") -> MultiLogger:
    run_dir = Path(run_dir)
    loggers: list[Logger] = [JsonlLogger(run_dir / f"{name}.jsonl")]
    if tensorboard:
        loggers.append(TensorBoardLogger(run_dir / "tensorboard"))
    return MultiLogger(*loggers)


def read_jsonl(path: str | Path) -> Iterator[dict[str, Any]]:
    """The records of a JSONL log. A torn last line (a crash mid-write) is skipped; a
    malformed line elsewhere is skipped with a warning naming it (the file is damaged)."""
    with Path(path).open() as f:
        lines = f.readlines()
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if number < len(lines) or line.endswith("\n"):
                warnings.warn(f"{path}:{number}: not a JSON record, skipped", stacklevel=2)
            continue
        if isinstance(record, dict):
            yield record


def truncate_jsonl(path: str | Path, last_step: int) -> int:
    """Keep the records up to `last_step` in the log (a run going back to a checkpoint
    rolls back the steps after it, so no step is ever in the log twice); the others move
    to <name>.rolled_back.jsonl, nothing is deleted. Rewritten atomically. Returns how
    many records moved."""
    path = Path(path)
    if not path.is_file():
        return 0
    lines = path.read_text().splitlines(keepends=True)
    kept, moved = [], []
    for line in lines:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            record = None  # a torn line: its record was never complete
        line = line if line.endswith("\n") else line + "\n"
        (kept if isinstance(record, dict) and record.get("step", 0) <= last_step else moved).append(line)
    if not moved:
        return 0
    with path.with_name(f"{path.stem}.rolled_back.jsonl").open("a") as f:
        f.writelines(moved)
        f.flush()
        os.fsync(f.fileno())
    tmp = path.with_name(f".{path.name}.tmp")
    with tmp.open("w") as f:
        f.writelines(kept)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return len(moved)

"""Loggers behind one interface: `write(values, step)`.

JSONL in the run directory is the source of truth (one object per line, with the
step and wall time); TensorBoard event files are a view of the same numbers, tags
grouped by prefix (`losses/...`, `errors/...`, `perf/...`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Protocol


class Logger(Protocol):
    def write(self, values: dict[str, Any], step: int) -> None: ...

    def close(self) -> None: ...


class JsonlLogger:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a", buffering=1)  # line-buffered: a crash loses no line

    def write(self, values: dict[str, Any], step: int) -> None:
        self._file.write(json.dumps({"step": step, "time": time.time(), **values}, allow_nan=True) + "\n")

    def close(self) -> None:
        self._file.close()


class TensorBoardLogger:
    """Flushed by the writer's own thread every `flush_secs` (a flush per write cost the
    parameter server ~1 ms per push), and at close."""

    def __init__(self, log_dir: str | Path, flush_secs: float = 10.0):
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(str(log_dir), flush_secs=flush_secs)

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
    """The records of a JSONL log; a torn last line (crash mid-write) is skipped."""
    with Path(path).open() as f:
        for line in f:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(record, dict):
                yield record


"""The parameter server's records, off the gradient path: one writer thread writes, in push
order, each push's and test's line to metrics.jsonl (the source of truth), every test's runs
to tests.jsonl, the TensorBoard view and the Ray metrics, and saves the checkpoints the push
thread snapshotted, each only after every record before it is written (a checkpoint is never
ahead of the log). `background=False` writes inline (benchmarks.scale's comparison).

A failed log write (a full disk) keeps the record and every later one in memory, retries
them every RETRY_S, and is reported (`error`) until they are written: the launcher then ends
the run cleanly; no line is ever torn (the log is cut back to the last whole one).
"""

from __future__ import annotations

import collections
import dataclasses
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from aec_dist.interfaces import CURVE_BLOCK, LogRecord, PushRecord, TestRecord
from aec_dist.learner.evaluation import test_record
from aec_dist.logs import JsonlLogger, LogWriteError, TensorBoardLogger, WindowMeanLogger, read_jsonl, truncate_jsonl
from aec_dist.param_server.metrics import RunMetrics

CURVE_PREFIXES = ("losses/", "rewards/", "errors/train_")
RETRY_S = 5.0


class Recorder:
    def __init__(self, run_dir: Path, run_id: str, episodes: int, restored: bool, tensorboard: bool,
                 save: Callable[[Any], None], background: bool = True):
        """episodes: the count the run continues from; the logs' later steps (of a crash or an
        earlier incarnation) move to *.rolled_back.jsonl, so no step is ever logged twice.
        save: writes a checkpoint snapshot (the push thread's) once the log holds its step."""
        self.run_dir, self.save = run_dir, save
        log_path = run_dir / "metrics.jsonl"
        truncate_jsonl(log_path, episodes)
        truncate_jsonl(run_dir / "tests.jsonl", episodes)
        self.history, self.logged_to = self._history_from_log(log_path)
        self._block: list[dict] = []
        self.log = JsonlLogger(log_path)
        self.test_runs = JsonlLogger(run_dir / "tests.jsonl")  # joint x start x stimulus errors: apart, to keep
        # the log's records small
        self.tensorboard = (WindowMeanLogger(TensorBoardLogger(run_dir / "tensorboard",
                                                               purge_step=episodes + 1 if restored else None))
                            if tensorboard else None)
        self.metrics = RunMetrics(run_id)
        self.error = ""
        """Why records are waiting to be written ("" when none are): reported in the status."""
        self.view_error = ""
        """The last failed TensorBoard, Ray-metrics or checkpoint step after a record (the run goes on): in the
        status's writer_error."""
        self._pending: collections.deque = collections.deque()  # records whose log write failed, in order
        self._lock = threading.Lock()  # history: the writer appends, status and curves read
        self._snapshot: Any = None  # the newest checkpoint snapshot not saved yet (one, however slow the saves)
        self.superseded = 0
        """Due checkpoints replaced by a newer one before the writer reached them (saves slower than the cadence)."""
        self._busy_since: float | None = None  # when the writer took the item it is on
        self._outbox: queue.Queue | None = None
        if background:
            self._outbox = queue.Queue()
            self._writer = threading.Thread(target=self._loop, name="aec-server-writer", daemon=True)
            self._writer.start()

    def _history_from_log(self, path: Path) -> tuple[dict[str, list], int]:
        """The curves so far from the run's own log (after a restart), and its last step."""
        history: dict[str, list] = {"tests": [], "large_tests": [], "losses": [], "perturbations": []}
        last = 0
        if path.is_file():
            block: list[dict] = []
            for r in read_jsonl(path):
                last = max(last, int(r.get("step", 0)))
                if "errors/test_pan" in r:
                    history["tests"].append(r)
                elif "errors/large_test_pan" in r:
                    history["large_tests"].append(r)
                elif "perturbation/index" in r:
                    history["perturbations"].append(r["step"])
                elif r.get("applied"):
                    block.append(r)
                    if len(block) == CURVE_BLOCK:
                        history["losses"].append(block_mean(block))
                        block = []
        return history, last

    # --- from the push and control threads ---
    def emit(self, item: LogRecord) -> None:
        if isinstance(item, PushRecord) and item.checkpoint is not None:
            # Only the newest snapshot waits (each is ~18 MB and the buffers): an older one not
            # saved yet is dropped; the record keeps the version it is to be saved after.
            with self._lock:
                self.superseded += self._snapshot is not None
                self._snapshot = item.checkpoint
            item = dataclasses.replace(item, checkpoint=item.checkpoint.version)
        if isinstance(item, PushRecord) and item.applied:
            with self._lock:
                self._block.append({"step": item.step, **item.summary})
                if len(self._block) == CURVE_BLOCK:
                    self.history["losses"].append(block_mean(self._block))
                    self._block = []
        elif isinstance(item, TestRecord) and (item.stats is not None or item.large):  # a test, not a mark
            with self._lock:
                self.history["large_tests" if item.large else "tests"].append({"step": item.step, **item.values})
        if self._outbox is None:
            self._write(item)
        else:
            self._outbox.put(item)

    def test(self, result: dict) -> None:
        """An evaluator's result: its statistics into the log and history, every run's error into tests.jsonl."""
        large = bool(result.get("large"))
        values: dict[str, Any] = test_record(result)
        values.update({"eval/version": result["version"], "eval/episode": result["episode"],
                       "perf/eval_s": result.get("seconds", 0.0), "perf/eval_cpu_s": result.get("cpu_seconds", 0.0),
                       "eval/perturbation": result.get("perturbation", -1),
                       "eval/large": int(large), "eval/stimuli": result["n_stimuli"], "eval/parts": result.get("parts", 1),
                       "eval/weights": result.get("weights", "raw")})
        runs = {"weights": result.get("weights", "raw"), "large": large, "starts": result["starts"],
                "final": result["final"], **({"raw_final": result["raw"]["final"]} if "raw" in result else {})}
        self.emit(TestRecord(step=result["episode"], values=values, large=large,
                             stats=None if large else result["stats"], runs=runs))

    def drain(self, timeout: float = 60.0) -> bool:
        """Wait until every record queued so far is written (not those queued meanwhile);
        False if they could not all be (a failing disk: see `error`)."""
        if self._outbox is not None:
            marker = threading.Event()
            self._outbox.put(marker)
            if not marker.wait(timeout):
                return False
        return not self._pending

    def sync(self) -> None:
        """The log on the disk before a checkpoint is saved (a failure is a view error: the run goes on)."""
        try:
            self.log.sync()
        except OSError as e:
            self.view_error = f"the log could not be synced before a checkpoint: {e}"

    def stuck(self, bound_s: float) -> str:
        """Why the writer is to be taken as failed ("" if it is not): one item (a log write, a
        checkpoint save) has held it longer than bound_s (a hung disk or NFS mount)."""
        since = self._busy_since
        if since is None or time.monotonic() - since <= bound_s:
            return ""
        return (f"the log writer has been stuck for {time.monotonic() - since:.0f} s on one record or checkpoint "
                f"(a hung disk?); {self.backlog()} record(s) wait")

    def backlog(self) -> int:
        return (self._outbox.qsize() if self._outbox is not None else 0) + len(self._pending)

    def snapshot(self) -> dict[str, list]:
        with self._lock:
            return {k: list(v) for k, v in self.history.items()}

    # --- the writer thread ---
    def _loop(self) -> None:
        while True:
            try:
                item = self._outbox.get(timeout=RETRY_S if self._pending else None)
            except queue.Empty:
                item = False  # retry what waits
            if item is None:
                break
            self._busy_since = time.monotonic()
            try:
                if item is False or isinstance(item, threading.Event):  # a drain() marker: all before it handled
                    self._flush_pending()
                else:
                    self._write(item)
            except Exception as e:  # noqa: BLE001 - the writer thread must outlive any one record
                self.view_error = f"{type(e).__name__}: {e}"
                print(f"parameter server: writing a record failed: {self.view_error}", file=sys.stderr, flush=True)
            finally:
                self._busy_since = None
                if isinstance(item, threading.Event):
                    item.set()

    def _write(self, item: LogRecord) -> None:
        if self._pending:  # in order: nothing passes a record that waits
            self._pending.append(item)
            self._flush_pending()
            return
        try:
            self.log.write(item.values, item.step)
        except LogWriteError as e:
            self.error = f"the run's log cannot be written ({e}); {len(self._pending) + 1} record(s) wait in memory"
            print(f"parameter server: {self.error}", file=sys.stderr, flush=True)
            self._pending.append(item)
            return
        self.logged_to = max(self.logged_to, item.step)
        self._views(item)

    def _flush_pending(self) -> None:
        while self._pending:
            item = self._pending[0]
            try:
                self.log.write(item.values, item.step)
            except LogWriteError as e:
                self.error = f"the run's log cannot be written ({e}); {len(self._pending)} record(s) wait in memory"
                return
            self._pending.popleft()
            self.logged_to = max(self.logged_to, item.step)
            self._views(item)
        self.error = ""

    def _views(self, item: LogRecord) -> None:
        """What follows a record once the log holds it: its views, its test runs, its checkpoint."""
        try:
            if isinstance(item, PushRecord):
                if self.tensorboard is not None:
                    self.tensorboard.write(item.values, item.step)
                self.metrics.on_push(item)
            else:
                if self.tensorboard is not None:
                    self.tensorboard.write_through({k: v for k, v in item.values.items() if not isinstance(v, str)},
                                                   item.step)
                if isinstance(item, TestRecord):
                    if item.stats is not None:  # a periodic test: the curve's gauges
                        self.metrics.on_test(item.stats)
                    if item.runs is not None:
                        self.test_runs.write(item.runs, item.step)
        except Exception as e:  # noqa: BLE001 - a view (TensorBoard, Prometheus) failing loses no record
            self.view_error = f"{type(e).__name__}: {e}"
            print(f"parameter server: a view of the log failed: {self.view_error}", file=sys.stderr, flush=True)
        if isinstance(item, PushRecord) and item.checkpoint is not None:
            with self._lock:  # (a newer snapshot replaced it: that one is saved after its own record)
                snapshot = self._snapshot if self._snapshot is not None and self._snapshot.version == item.checkpoint \
                    else None
                if snapshot is not None:
                    self._snapshot = None
            if snapshot is not None:
                self.sync()
                self.save(snapshot)

    def close(self, timeout: float = 60.0) -> None:
        if self._outbox is not None:
            self._outbox.put(None)
            self._writer.join(timeout=timeout)
            if self._writer.is_alive():  # stuck on a write: the files stay its own (no second writer)
                print(f"parameter server: the log writer did not finish within {timeout:g} s; "
                      f"{self.backlog()} record(s) not written", file=sys.stderr, flush=True)
                return
        self._flush_pending()
        if self._pending:
            print(f"parameter server: {len(self._pending)} record(s) could not be written: {self.error}",
                  file=sys.stderr, flush=True)
        self.log.close()
        self.test_runs.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


def block_mean(records: list[dict]) -> dict[str, float]:
    keys = {k for r in records for k in r if k.startswith(CURVE_PREFIXES)}
    out = {k: float(np.mean([r[k] for r in records if k in r])) for k in sorted(keys)}
    return {"episode": records[-1]["step"], "n": len(records), **out}


def merge(blocks: list[dict]) -> dict[str, float]:
    if len(blocks) == 1:
        return blocks[0]
    n = sum(b["n"] for b in blocks)
    keys = {k for b in blocks for k in b if k not in ("episode", "n")}
    out = {k: sum(b[k] * b["n"] for b in blocks if k in b) / sum(b["n"] for b in blocks if k in b)
           for k in sorted(keys)}
    return {"episode": blocks[-1]["episode"], "n": n, **out}


def merged_curve(losses: list[dict], max_points: int) -> list[dict]:
    """The loss blocks merged further to at most max_points."""
    step = max(1, -(-len(losses) // max(1, max_points)))
    return [merge(losses[i:i + step]) for i in range(0, len(losses), step)]


"""What outlives the parameter server: its checkpoints (each a snapshot the push thread took,
saved once the log holds its step; never going back a version) and their copy at --storage
(the checkpoint as it is written, the logs every storage_sync_s, a last copy at the end)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from aec_dist.config import Config
from aec_dist.learner import checkpoint
from aec_dist.storage import RunStorage, StorageError, Syncer


@dataclass
class Snapshot:
    """What a checkpoint saves, copied under the server's lock as one version's state."""

    version: int
    counters: dict[str, int]
    state: Any
    """The applier's part (weights, Adam, averaged weights; or the shards' pending states)."""
    replay: dict[int, dict[str, np.ndarray]] = field(default_factory=dict)
    """Each worker's mirrored replay buffer (Mirrors.states())."""


def _retried_check(storage: RunStorage, tries: int = 6) -> str:
    """The storage's check after a restart, with back-off (1, 2, 4, 8, 16 s): "" once it passes,
    else the last error (reported; the run goes on and its uploads say the rest)."""
    error = ""
    for k in range(tries):
        try:
            storage.check()
            return ""
        except StorageError as e:
            error = f"after a restart: {e}"
            if k < tries - 1:
                time.sleep(2**k)
    return error


CLOSE_UPLOAD_S = 120.0
"""At the end, how long the last checkpoint's copy to --storage may take."""


class Durability:
    def __init__(self, config: Config, run_id: str, layout: list, state: Callable[[Any], tuple],
                 restored: bool, version: int, restarted: bool = False, continued: str = ""):
        """state: turns a snapshot's applier part into (weights, Adam state, averaged weights).
        restarted: Ray restarted this server; the storage was claimed at the run's start, and
        is not taken back from a run that claimed it since (its uploads are refused instead),
        and a storage that fails its check now is retried, not fatal (a restart must not kill
        a recoverable run). continued: the run this one continues (it takes the storage from it)."""
        self.config, self.run_id, self.layout, self.state = config, run_id, layout, state
        self.path = Path(config.run_dir) / checkpoint.FILE_NAME
        self.last = {"path": str(self.path) if restored else "", "version": version,
                     "time": time.time() if restored else 0.0}
        """The last checkpoint written (and why the latest attempt failed, if it did)."""
        self._lock = threading.Lock()  # one save at a time: a checkpoint never goes back a version
        self.storage = RunStorage(config.storage) if config.storage else None
        self.check_error = ""
        if self.storage is not None:  # checked here too: this node may lack what the launcher's had (credentials)
            if not restarted:
                self.storage.check()
                self.storage.claim(run_id, expected=continued)
            else:
                self.check_error = _retried_check(self.storage)
        self.syncer = (Syncer(self.storage, Path(config.run_dir), config.storage_sync_s, run_id)
                       if self.storage is not None else None)
        # the copy to --storage, on a thread of its own: a slow or hung storage never holds the log's
        # writer; only the newest checkpoint waits to be copied
        self._upload: tuple[Path, int] | None = None
        self._upload_wake = threading.Condition()
        self._uploading_since: float | None = None
        self._closing = False
        if self.storage is not None:
            self._uploader = threading.Thread(target=self._upload_loop, name="aec-checkpoint-upload", daemon=True)
            self._uploader.start()

    def save(self, snapshot: Snapshot) -> dict:
        version = snapshot.version
        with self._lock:
            if version < self.last["version"] and self.last["path"]:
                return dict(self.last)  # a newer one is saved already
            try:
                weights, adam, averaged = self.state(snapshot.state)  # sharded: gathered from the shards
                ckpt = checkpoint.Checkpoint(config=self.config, version=version, weights=weights, adam=adam,
                                             layout=self.layout, counters=snapshot.counters, run_id=self.run_id,
                                             averaged=averaged, replay=snapshot.replay)
                path = checkpoint.save(ckpt, self.path)
            except OSError as e:  # a full or failing disk: the previous checkpoint is intact (atomic rename)
                self.last["error"] = f"version {version} not saved: {e.strerror or e}"
                return dict(self.last)
            except Exception as e:  # noqa: BLE001 - a shard lost mid-gather: the previous checkpoint stands
                self.last["error"] = f"version {version} not saved: {type(e).__name__}: {e}"
                return dict(self.last)
            self.last = {"path": str(path), "version": version, "time": time.time()}
            if self.storage is not None:
                with self._upload_wake:
                    self._upload = (path, version)
                    self._upload_wake.notify()
            return dict(self.last)

    def _upload_loop(self) -> None:
        while True:
            with self._upload_wake:
                while self._upload is None and not self._closing:
                    self._upload_wake.wait()
                if self._upload is None:
                    return
                (path, version), self._upload = self._upload, None
                self._uploading_since = time.monotonic()
            try:  # (a save replacing the file meanwhile leaves this read on the file it opened)
                self.storage.upload(path, run_id=self.run_id)
                outcome = {"stored": self.storage.uri}
            except Exception as e:  # noqa: BLE001 - the local checkpoint stands; the status says so
                outcome = {"error": f"version {version} not copied to {self.storage.uri}: {e}"}
            finally:
                self._uploading_since = None
            with self._lock:
                if self.last["version"] == version:
                    self.last.update(outcome)

    def stuck(self, bound_s: float) -> str:
        """Why the copy to --storage is to be taken as failed ("" if it is not): one upload has
        taken longer than bound_s (a storage that hangs)."""
        since = self._uploading_since
        if since is None or time.monotonic() - since <= bound_s:
            return ""
        return f"the checkpoint's copy to --storage has been stuck for {time.monotonic() - since:.0f} s (a hung storage?)"

    def refused(self, version: int, why: str) -> dict:
        """A checkpoint not written (the log is behind it): said, the last one stands."""
        self.last["error"] = f"version {version} not saved: {why}"
        return dict(self.last)

    def info(self) -> dict:
        """The last checkpoint: a copy (dict() of a dict is one step under the GIL), not under
        the save lock, which a save holds through its upload."""
        return dict(self.last)

    def storage_error(self) -> str:
        return (self.syncer.error if self.syncer is not None else "") or self.check_error

    def ownership_lost(self) -> str:
        """Why the storage is no longer this run's ("" while it is): the run then stops."""
        return next((e for e in (self.storage_error(), self.last.get("error", "")) if "copy, not this run's" in e), "")

    def close(self) -> str:
        """The last copies to --storage (the checkpoint's, then the logs', everything closed and
        flushed); why one failed ("" if not)."""
        if self.syncer is None:
            return ""
        with self._upload_wake:  # the last checkpoint's copy first (bounded: a hung storage loses only it)
            self._closing = True
            self._upload_wake.notify()
        self._uploader.join(timeout=CLOSE_UPLOAD_S)
        self.syncer.stop()
        if self._uploader.is_alive():
            return f"the last checkpoint's copy did not finish within {CLOSE_UPLOAD_S:.0f} s"
        copy_error = self.last.get("error", "")  # (the last checkpoint's upload, if it failed)
        return self.syncer.error or (copy_error if "not copied" in copy_error else "")


def restore_source(ckpt_path: Path, run_id: str, resume: str, layout: list
                   ) -> tuple[Path | None, checkpoint.Checkpoint | None]:
    """What to continue from, loaded once: this run's own checkpoint (after a crash), else
    the --resume one, else (None, None). A checkpoint in the run directory that cannot be
    read (corrupt, a failing disk, no memory to load it) raises CheckpointError: taking it
    for another run's and starting over would silently lose the run's progress; so does
    one written by a different network."""
    if ckpt_path.is_file():
        own = checkpoint.load(ckpt_path)
        if own.run_id == run_id:
            checkpoint.check_layout(own.layout, layout, ckpt_path)
            return ckpt_path, own
    if not resume:
        return None, None
    path = checkpoint.resolve(resume)
    return path, checkpoint.load(path, expected_layout=layout)

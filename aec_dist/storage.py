"""Durable run storage: a copy of a run directory's files at a URI, kept as the run goes.

    --storage /mnt/shared/runs/exp1        a local or mounted path (a PVC, NFS)
    --storage s3://bucket/runs/exp1        S3 (or any S3-protocol store: ?endpoint_override=host:port&scheme=http)
    --storage gs://bucket/runs/exp1        Google Cloud Storage

through pyarrow.fs, the way Ray Train and Tune name `storage_path`. The run directory
stays on the local disk (appends, locks, TensorBoard are local file operations); the
parameter server copies each checkpoint there as soon as it is written, and the logs
(metrics.jsonl, run.json, TensorBoard events) every `storage_sync_s` and at the end.
`--resume URI` fetches the run from there first: a run survives the loss of the disk (a
pod's, a node's) up to its last checkpoint, with its log up to the last sync.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

CHECKPOINT = "checkpoint.pt"
OWNER = "aec_dist_run.json"
"""Names the run whose copy the storage holds: a fresh launch refuses a storage another run
owns, and a run checks it before each upload (two hosts sharing a URI do not interleave)."""
LOGS = ("metrics.jsonl", "metrics.rolled_back.jsonl", "tests.jsonl", "tests.rolled_back.jsonl", "run.json")
"""The logs a run keeps in its storage, besides tensorboard/ (the token never goes there)."""


CLAIM_SETTLE_S = 2.0
"""A remote claim is read back after this long: a claim by another launch within it wins."""


class StorageError(RuntimeError):
    """The storage URI cannot be used: the message says why."""


def is_uri(text: str) -> bool:
    return "://" in text


CREDENTIAL_KEYS = ("access_key", "secret_key", "session_token")
"""pyarrow's S3 URI options that carry credentials."""


def check_uri(flag: str, uri: str) -> None:
    """Refuse credentials inside a storage URI (s3://KEY:SECRET@bucket/..., ?secret_key=...):
    the URI is written to run.json, checkpoints, summaries and logs, and served by the status."""
    if not is_uri(uri):
        return
    parts = urlsplit(uri)
    if parts.username or parts.password or set(parse_qs(parts.query)) & set(CREDENTIAL_KEYS):
        raise StorageError(f"--{flag}: the URI holds credentials, which would be written to run.json, checkpoints "
                           "and logs and shown by the status: give them to the storage library instead (for S3: "
                           "AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_SESSION_TOKEN, a profile or a role)")


def local_path(uri: str) -> Path | None:
    """The local folder a storage names (a path, or a file:// URI, which pyarrow maps to the
    local filesystem), else None (s3://, gs://, ...)."""
    if not is_uri(uri):
        return Path(uri)
    if uri.startswith("file://"):
        from urllib.parse import unquote, urlsplit

        return Path(unquote(urlsplit(uri).path))
    return None


class RunStorage:
    """The files of one run at `uri` (a folder, created when first written)."""

    def __init__(self, uri: str):
        try:
            from pyarrow import fs
        except ImportError as e:  # pragma: no cover - a dependency of the project
            raise StorageError("--storage needs pyarrow") from e
        self.uri = uri
        self.local = local_path(uri)
        self.claimed = ""
        """The run this object claimed the storage for (its owner file is renewed if it disappears)."""
        """The local folder it is (a path or file:// URI): written to temporary names and moved."""
        try:
            self.fs, self.root = fs.FileSystem.from_uri(uri if is_uri(uri) else str(Path(uri).resolve()))
        except Exception as e:  # noqa: BLE001 - pyarrow raises several kinds for a bad URI
            raise StorageError(f"--storage {uri}: {e}") from e
        self._fs_module = fs
        self._lock = threading.Lock()

    def _path(self, name: str) -> str:
        return f"{self.root.rstrip('/')}/{name}"

    def check(self) -> None:
        """Fail now (with a clear error), not at the first checkpoint, if it cannot be written."""
        try:
            self.fs.create_dir(self.root, recursive=True)
            with self.fs.open_output_stream(self._path(".aec_dist_write_test")) as out:
                out.write(b"ok")
            self.fs.delete_file(self._path(".aec_dist_write_test"))
        except Exception as e:  # noqa: BLE001
            raise StorageError(f"cannot write to --storage {self.uri}: {e}") from e

    def owner(self) -> str:
        """The run id of the run whose copy this is: "" for an empty storage, "unknown" for one
        that holds a run's files without the owner file (written before it existed)."""
        try:
            with self.fs.open_input_stream(self._path(OWNER)) as f:
                return str(json.loads(f.read().decode()).get("run_id", "unknown"))
        except FileNotFoundError:
            return "unknown" if any(self.exists(n) for n in (CHECKPOINT, "metrics.jsonl")) else ""
        except (OSError, ValueError) as e:
            raise StorageError(f"--storage {self.uri}: cannot read {OWNER}: {e}") from e

    def claim(self, run_id: str, expected: str = "") -> None:
        """This run's copy from now on: taken from `expected` (the run it continues; "" for an
        empty storage). StorageError if another run holds it: two launches against one empty
        storage do not both train into it. On a local or file:// storage the claim of an empty
        one is atomic (the owner file is created exclusively); elsewhere (S3, GCS: pyarrow has
        no conditional write) it is written, then read back after CLAIM_SETTLE_S, so two claims
        within that window are not told apart (docs/operations.md)."""
        record = json.dumps({"run_id": run_id, "claimed": time.time()}).encode()
        with self._lock:
            self.fs.create_dir(self.root, recursive=True)
            owner = self.owner()
            if owner not in (expected, run_id):
                raise StorageError(f"--storage {self.uri} holds run {owner}'s copy (claimed meanwhile): not taking it")
            if self.local is not None:
                path = self.local / OWNER
                try:
                    if owner in ("", "unknown"):
                        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                    else:
                        fd = os.open(path.with_name(f".{OWNER}.part"), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
                except FileExistsError:
                    raise StorageError(f"--storage {self.uri} was claimed by run {self.owner()} meanwhile: not "
                                       "taking it") from None
                with os.fdopen(fd, "wb") as out:
                    out.write(record)
                if owner not in ("", "unknown"):
                    os.replace(path.with_name(f".{OWNER}.part"), path)
                self.claimed = run_id
                return
            with self.fs.open_output_stream(self._path(OWNER)) as out:
                out.write(record)
        time.sleep(CLAIM_SETTLE_S)
        if (now := self.owner()) != run_id:
            raise StorageError(f"--storage {self.uri} was claimed by run {now} at the same time: not taking it")
        self.claimed = run_id

    def check_owner(self, run_id: str) -> None:
        owner = self.owner()
        if owner == "unknown" and self.claimed == run_id:  # its owner file expired (a lifecycle rule): claim it again
            self.claim(run_id, expected="unknown")
            owner = self.owner()
        if owner != run_id:
            raise StorageError(f"--storage {self.uri} now holds run {owner or 'nothing'}'s copy, not this run's "
                               f"({run_id}): not overwriting it")

    def upload(self, local: Path, name: str | None = None, run_id: str = "") -> None:
        """Copy one local file there (written whole, then visible: S3 and GCS objects appear
        at close; a local path or file:// URI is written to a temporary name and moved); with
        run_id, only while the storage is that run's."""
        if run_id:
            self.check_owner(run_id)
        name = name or local.name
        parent = Path(name).parent
        with self._lock:
            self.fs.create_dir(self._path(str(parent)) if str(parent) != "." else self.root, recursive=True)
            tmp = self._path(str(parent / f".{Path(name).name}.part")) if self.local is not None else self._path(name)
            with local.open("rb") as src, self.fs.open_output_stream(tmp) as out:
                while chunk := src.read(1 << 22):
                    out.write(chunk)
            if tmp != self._path(name):
                self.fs.move(tmp, self._path(name))

    def upload_logs(self, run_dir: Path, run_id: str = "") -> None:
        """The run's logs and TensorBoard events (those that exist; the checkpoint is copied
        when it is written), while the storage is run_id's."""
        if run_id:
            self.check_owner(run_id)
        for name in LOGS:
            if (run_dir / name).is_file():
                self.upload(run_dir / name)
        board = run_dir / "tensorboard"
        if board.is_dir():
            for event in sorted(board.iterdir()):
                if event.is_file():
                    self.upload(event, f"tensorboard/{event.name}")

    def exists(self, name: str) -> bool:
        info = self.fs.get_file_info(self._path(name))
        return info.type == self._fs_module.FileType.File

    def download(self, name: str, local: Path, tries: int = 3) -> None:
        """One file, written to a temporary name and moved: an interrupted fetch leaves no partial file.
        Read in one request: S3 and GCS serve one version of an object per request, while reads in
        ranges can mix the old and the new copy of a checkpoint being replaced (seen in CI: a
        torn zip); a copy whose size changed under the read is fetched again."""
        local.parent.mkdir(parents=True, exist_ok=True)
        part = local.with_name(f".{local.name}.part")
        for _ in range(tries):
            with self.fs.open_input_file(self._path(name)) as src:
                size = src.size()
                data = src.read()
            if len(data) == size == self.fs.get_file_info(self._path(name)).size:
                break
        else:
            raise StorageError(f"--storage {self.uri}: {name} changed under {tries} reads in a row")
        part.write_bytes(data)
        part.replace(local)

    def download_run(self, run_dir: Path, skip: tuple[str, ...] = ()) -> list[str]:
        """Fetch the run's files into run_dir (not run.json: the continuation writes its own
        lineage, nor those in `skip`); returns the names fetched."""
        run_dir.mkdir(parents=True, exist_ok=True)
        fetched = []
        names = [CHECKPOINT, *LOGS]
        selector = self._fs_module.FileSelector(self._path("tensorboard"), allow_not_found=True)
        names += [f"tensorboard/{Path(i.path).name}" for i in self.fs.get_file_info(selector)
                  if i.type == self._fs_module.FileType.File]
        for name in names:
            if name != "run.json" and name not in skip and self.exists(name):
                self.download(name, run_dir / name)
                fetched.append(name)
        return fetched


class Syncer:
    """Uploads a run's logs every `every_s` seconds in a background thread, and at stop."""

    def __init__(self, storage: RunStorage, run_dir: Path, every_s: float, run_id: str = ""):
        self.storage, self.run_dir, self.every_s, self.run_id = storage, run_dir, every_s, run_id
        self._stop = threading.Event()
        self.error = ""
        self._thread = threading.Thread(target=self._loop, name="aec-storage-sync", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.wait(self.every_s):
            self.sync()

    def sync(self) -> None:
        try:
            self.storage.upload_logs(self.run_dir, self.run_id)
            self.error = ""
        except StorageError as e:  # says what and where already
            self.error = str(e)
        except Exception as e:  # noqa: BLE001 - reported in the status; the run goes on
            self.error = f"{type(e).__name__}: {e}"

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=60)
        self.sync()

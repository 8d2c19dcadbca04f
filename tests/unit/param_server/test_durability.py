"""Checkpoints and their copy to --storage without Ray: the copy runs on its own thread (a hung
storage never holds the log's writer), only the newest checkpoint waits to be copied, a stuck
copy is said, and the last one is made (or its failure said) at close."""

import threading
import time

import numpy as np
import torch

from aec_dist.config import Config
from aec_dist.learner import checkpoint
from aec_dist.learner.networks import AECNet
from aec_dist.param_server.durability import Durability, Snapshot


def test_a_hung_storage_holds_only_its_copy_and_the_newest_checkpoint_is_copied_last(tmp_path):
    net = AECNet()
    n = net.n_params
    state = (np.zeros(n, np.float32), {"step": 0, "exp_avg": torch.zeros(n), "exp_avg_sq": torch.zeros(n)}, None)
    config = Config(run_dir=str(tmp_path / "run"), storage=str(tmp_path / "store"), storage_sync_s=3600)
    durability = Durability(config, "run-1", net.layout, lambda s: s, restored=False, version=0)
    gate, copied = threading.Event(), []
    upload = durability.storage.upload

    def hung_upload(path, name=None, run_id=""):
        version = checkpoint.load(path).version
        if not copied:
            copied.append(version)
            gate.wait(30)  # the first copy hangs (an NFS server gone)
        else:
            copied.append(version)
        upload(path, name, run_id)

    durability.storage.upload = hung_upload
    try:
        started = time.monotonic()
        for version in (1, 2, 3):  # each local save returns at once: the writer is never held by the copy
            assert durability.save(Snapshot(version, {"episodes": version}, state))["version"] == version
        assert time.monotonic() - started < 10
        time.sleep(0.3)
        assert copied == [1] and "has been stuck for" in durability.stuck(0.1)
        gate.set()
        assert durability.close() == ""
        assert copied == [1, 3] and checkpoint.load(tmp_path / "store").version == 3  # 2 was replaced by 3
        assert durability.info()["stored"] == str(tmp_path / "store") and durability.stuck(0.1) == ""
    finally:
        gate.set()


def test_claiming_a_storage_is_atomic_locally_and_a_restart_retries_its_check(tmp_path, monkeypatch):
    """Two launches against one empty storage: the second claim fails, whoever was first (the
    owner file is created exclusively); a continuation takes it from the run it continues. A
    server restarting while the storage fails its check is not killed: the check is retried."""
    import pytest

    from aec_dist.param_server import durability
    from aec_dist.storage import RunStorage, StorageError

    storage = RunStorage(str(tmp_path / "store"))
    storage.claim("run-a")
    with pytest.raises(StorageError, match="holds run run-a's copy"):
        RunStorage(str(tmp_path / "store")).claim("run-b")
    storage.claim("run-c", expected="run-a")
    assert storage.owner() == "run-c"
    failures = []

    def flaky_check():
        if len(failures) < 2:
            failures.append(1)
            raise StorageError("503 SlowDown")

    monkeypatch.setattr(storage, "check", flaky_check)
    monkeypatch.setattr(durability.time, "sleep", lambda s: None)
    assert durability._retried_check(storage) == "" and len(failures) == 2
    monkeypatch.setattr(storage, "check", lambda: (_ for _ in ()).throw(StorageError("gone")))
    assert durability._retried_check(storage) == "after a restart: gone"


def test_an_owner_file_that_expired_is_claimed_again_by_its_run(tmp_path):
    """An S3 lifecycle rule that expires the owner file mid-run: the run that claimed the
    storage claims it again at its next upload, instead of having every upload refused."""
    from aec_dist.storage import OWNER, RunStorage

    storage = RunStorage(str(tmp_path / "store"))
    storage.claim("run-a")
    (tmp_path / "run").mkdir()
    (tmp_path / "run" / "metrics.jsonl").write_text("{}\n")
    storage.upload(tmp_path / "run" / "metrics.jsonl", run_id="run-a")
    (tmp_path / "store" / OWNER).unlink()  # expired
    assert storage.owner() == "unknown"
    storage.upload(tmp_path / "run" / "metrics.jsonl", run_id="run-a")
    assert storage.owner() == "run-a"

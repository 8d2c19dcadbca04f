"""Durable run storage (--storage): a local folder, and S3 for real through moto's
S3-protocol server on loopback (no mock of the client): a run whose disk is lost is
resumed from its bucket with every step counted once."""

import os
import shutil

import pytest

from aec_dist.learner import checkpoint
from aec_dist.logs import read_jsonl
from aec_dist.storage import RunStorage, StorageError
from tests.ray_helpers import free_port, launch, tiny


@pytest.fixture(scope="module")
def s3_uri():
    from moto.server import ThreadedMotoServer
    from pyarrow import fs

    port = free_port()
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)
    server.start()
    credentials = {"AWS_ACCESS_KEY_ID": "test", "AWS_SECRET_ACCESS_KEY": "test", "AWS_DEFAULT_REGION": "us-east-1"}
    saved = {k: os.environ.get(k) for k in credentials}
    os.environ.update(credentials)  # the launches (and their Ray workers) inherit them
    try:
        fs.S3FileSystem(endpoint_override=f"127.0.0.1:{port}", scheme="http", region="us-east-1",
                        allow_bucket_creation=True).create_dir("runs")
        yield f"s3://runs/exp1?endpoint_override=127.0.0.1:{port}&scheme=http&region=us-east-1"
    finally:
        server.stop()
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


def test_files_round_trip_through_a_local_storage_folder(tmp_path):
    run = tmp_path / "run"
    (run / "tensorboard").mkdir(parents=True)
    (run / "metrics.jsonl").write_text('{"step": 1}\n')
    (run / "checkpoint.pt").write_bytes(b"x" * 10)
    (run / "tensorboard" / "events.out.tfevents.1").write_bytes(b"e")
    (run / "grpc_token").write_text("secret\n")
    storage = RunStorage(str(tmp_path / "store"))
    storage.check()
    storage.upload(run / "checkpoint.pt")
    storage.upload_logs(run)
    assert not (tmp_path / "store" / "grpc_token").exists()  # the token stays local
    fetched = RunStorage(str(tmp_path / "store")).download_run(tmp_path / "back")
    assert sorted(fetched) == ["checkpoint.pt", "metrics.jsonl", "tensorboard/events.out.tfevents.1"]
    assert (tmp_path / "back" / "checkpoint.pt").read_bytes() == b"x" * 10


def test_a_run_survives_the_loss_of_its_disk(tmp_path, s3_uri):
    first = launch(["--workers", "2", "--episodes", "30", "--eval-every", "0", "--checkpoint-every", "10",
                    "--storage", s3_uri, "--storage-sync-s", "1", "--run-dir", "a", *tiny()], cwd=tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    shutil.rmtree(tmp_path / "a")  # the disk (a pod's, a node's) is gone; the bucket is not
    second = launch(["--workers", "2", "--episodes", "50", "--eval-every", "0", "--resume", s3_uri,
                     "--storage", s3_uri, "--run-dir", "b", *tiny()], cwd=tmp_path)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "fetched checkpoint.pt, metrics.jsonl" in second.stdout
    b = checkpoint.load(tmp_path / "b")
    assert b.version == 50 and b.counters["episodes"] == 50
    steps = sorted(r["step"] for r in read_jsonl(tmp_path / "b" / "metrics.jsonl") if r.get("applied"))
    assert steps == list(range(1, 51))  # the log goes on from the bucket's copy, no step twice
    assert RunStorage(s3_uri).exists("checkpoint.pt")


def test_storage_that_cannot_be_written_is_a_clear_error(tmp_path):
    port = free_port()  # nothing listens there
    out = launch(["--episodes", "4", "--storage", f"s3://runs/x?endpoint_override=127.0.0.1:{port}&scheme=http",
                  "--run-dir", "run", *tiny()], cwd=tmp_path, timeout=120,
                 env={**os.environ, "AWS_ACCESS_KEY_ID": "t", "AWS_SECRET_ACCESS_KEY": "t",
                      "AWS_EC2_METADATA_DISABLED": "true"})
    assert out.returncode == 2 and "cannot write to --storage s3://runs/x" in out.stderr, out.stderr
    with pytest.raises(StorageError):
        RunStorage("nosuchscheme://x")

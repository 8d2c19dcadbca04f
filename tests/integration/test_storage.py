"""Durable run storage (--storage): a local folder, and S3 for real through moto's
S3-protocol server on loopback (no mock of the client): a run whose disk is lost is
resumed from its bucket with every step counted once."""

import contextlib
import os
import shutil
import signal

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


def test_a_copy_replaced_while_it_is_fetched_is_never_torn(tmp_path, s3_uri):
    """A run keeps replacing its checkpoint in the bucket while a resume or a peek fetches it:
    every fetch is one whole copy, never the head of one and the tail of the next (CI saw a
    torn zip when the fetch read 4 MB ranges)."""
    import threading

    storage = RunStorage(s3_uri.replace("exp1", "torn"))
    copies = {c: tmp_path / f"{c}.bin" for c in "ab"}
    for c, path in copies.items():
        path.write_bytes(c.encode() * (9 << 20))  # 9 MB: three 4 MB ranges under the old read
    storage.upload(copies["a"], "checkpoint.pt")
    stop = threading.Event()

    def replace():
        while not stop.is_set():
            for path in copies.values():
                storage.upload(path, "checkpoint.pt")

    writer = threading.Thread(target=replace, daemon=True)
    writer.start()
    try:
        for i in range(12):
            storage.download("checkpoint.pt", tmp_path / "got" / "checkpoint.pt")
            data = (tmp_path / "got" / "checkpoint.pt").read_bytes()
            assert len(data) == 9 << 20 and data.count(data[:1]) == len(data), f"fetch {i} mixes two copies"
    finally:
        stop.set()
        writer.join()


@pytest.mark.slow
def test_a_run_survives_the_loss_of_its_disk(tmp_path, s3_uri):
    """The disk (a pod's, a node's) is lost mid-run, with the launcher and its Ray (SIGKILL),
    not after a clean finish: the run goes on from the bucket's copy, losing only what is
    newer than its last checkpoint there, and counts every step once."""
    from tests.ray_helpers import descendants, start_launch, wait_for

    proc = start_launch(["--workers", "2", "--episodes", "0", "--eval-every", "0", "--checkpoint-every", "10",
                         "--storage", s3_uri, "--storage-sync-s", "1", "--run-dir", "a", *tiny()], cwd=tmp_path)
    try:
        storage = RunStorage(s3_uri)

        def stored_version():
            if not storage.exists("checkpoint.pt"):
                return 0
            storage.download("checkpoint.pt", tmp_path / "peek" / "checkpoint.pt")
            return checkpoint.load(tmp_path / "peek").version

        wait_for(lambda: stored_version() >= 20, interval=2, what="two checkpoints in the bucket")
    finally:
        for pid in [proc.pid, *descendants(proc.pid)]:  # the node dies: the launcher, its Ray, every actor
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        proc.wait()
    shutil.rmtree(tmp_path / "a")  # the disk is gone; the bucket is not
    stored = stored_version()
    second = launch(["--workers", "2", "--episodes", str(stored + 20), "--eval-every", "0", "--resume", s3_uri,
                     "--run-dir", "b", *tiny()], cwd=tmp_path)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "fetched checkpoint.pt, metrics.jsonl" in second.stdout
    b = checkpoint.load(tmp_path / "b")
    assert b.version == stored + 20 and b.counters["episodes"] == stored + 20  # from the bucket's checkpoint on
    steps = sorted(r["step"] for r in read_jsonl(tmp_path / "b" / "metrics.jsonl") if r.get("applied"))
    assert steps == sorted(set(steps)) and steps[-1] == stored + 20  # the log goes on from the bucket's, no step twice
    assert set(range(stored + 1, stored + 21)) <= set(steps)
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


@pytest.mark.parametrize("uri", ["s3://AKIAEXAMPLE:secretkey@runs/x", "s3://runs/x?access_key=AKIA&secret_key=s",
                                 "gs://runs/x?session_token=t"])
def test_credentials_in_a_storage_uri_are_refused_and_nothing_is_written(tmp_path, capsys, uri):
    from aec_dist import launch as cli

    for flag in ("--storage", "--resume"):
        assert cli.main([flag, uri, "--run-dir", str(tmp_path / "run"), *tiny()]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"error: {flag}: the URI holds credentials" in err
        assert "AWS_ACCESS_KEY_ID" in err and "secret" not in err.replace("AWS_SECRET_ACCESS_KEY", "")
    assert not (tmp_path / "run").exists()


def test_a_storage_inside_the_run_directory_is_refused(tmp_path, capsys):
    from aec_dist import launch as cli

    for storage in (tmp_path / "run", tmp_path / "run" / "copy", tmp_path):
        assert cli.main(["--storage", str(storage), "--run-dir", str(tmp_path / "run"), *tiny()]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "overlaps --run-dir" in err and "outside the run directory" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_a_storage_holding_another_run_is_refused_then_taken_only_by_that_runs_continuation(tmp_path, capsys):
    from aec_dist import launch as cli

    store = tmp_path / "store"
    first = launch(["--workers", "1", "--episodes", "12", "--eval-every", "0", "--checkpoint-every", "6",
                    "--storage", str(store), "--storage-sync-s", "1", "--run-dir", "a", *tiny()], cwd=tmp_path)
    assert first.returncode == 0, first.stdout + first.stderr
    owner = RunStorage(str(store)).owner()
    assert owner == checkpoint.load(tmp_path / "a").run_id
    before = {p.name: p.read_bytes() for p in store.iterdir() if p.is_file()}
    # a fresh launch (a re-run of a job after a lost disk, another host) would replace it: refused
    assert cli.main(["--storage", str(store), "--run-dir", str(tmp_path / "b"), *tiny()]) == 2
    assert f"holds another run's copy (run {owner})" in capsys.readouterr().err
    assert not (tmp_path / "b").exists() and {p.name: p.read_bytes() for p in store.iterdir() if p.is_file()} == before
    # continuing that run takes the storage over
    second = launch(["--workers", "1", "--episodes", "18", "--eval-every", "0", "--resume", "a", "--storage",
                     str(store), "--run-dir", "c", *tiny()], cwd=tmp_path)
    assert second.returncode == 0, second.stdout + second.stderr
    assert RunStorage(str(store)).owner() == checkpoint.load(tmp_path / "c").run_id != owner


@pytest.mark.slow
def test_storage_that_fails_mid_run_is_reported_and_the_run_ends_with_an_error(tmp_path, status_stub):
    """Another run (another host) takes the storage over mid-run: this run's copies are then
    refused (its files are not overwritten), the status and the progress line say why, the
    run stops by itself (training on would only pile up refused copies) and the launch ends
    with an error: its last copy did not happen."""

    from tests.ray_helpers import Output, grpc_address, grpc_status, start_launch, wait_for

    store = tmp_path / "store"
    flags = tiny()
    proc = start_launch(["--workers", "1", "--episodes", "0", "--eval-every", "0", "--storage", str(store),
                         "--storage-sync-s", "1", "--run-dir", "run", *flags], cwd=tmp_path)
    output = Output(proc)
    stub = status_stub(grpc_address(flags))
    try:
        wait_for(lambda: (st := grpc_status(stub)) and st.episodes >= 3 and (store / "metrics.jsonl").is_file(),
                 what="a first copy")
        storage = RunStorage(str(store))
        with pytest.raises(StorageError, match="claimed meanwhile"):  # a fresh claim of a run's storage: refused
            storage.claim("someone-else")
        storage.claim("someone-else", expected=storage.owner())  # a continuation of the run takes it over
        failed = wait_for(lambda: (st := grpc_status(stub)) and st.storage_error and st, what="the sync to fail")
        assert "holds run someone-else's copy, not this run's" in failed.storage_error
        (store / "metrics.jsonl").write_text("theirs\n")  # (after a refused sync: none of ours is under way)
        out = output.wait(timeout=180)  # it stops by itself
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
    assert "stopping: the run lost its --storage" in out and "storage: --storage" in out, out
    assert proc.returncode == 1 and "error: the last copy to --storage failed" in out, out
    assert (store / "metrics.jsonl").read_text() == "theirs\n"  # not overwritten


def test_a_file_uri_storage_is_written_like_a_local_one(tmp_path):
    """file:// is the local filesystem: each upload goes to a temporary name and is moved, so
    one interrupted mid-copy leaves the previous good copy in place."""
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoint.pt").write_bytes(b"good")
    storage = RunStorage(f"file://{tmp_path / 'store'}")
    assert storage.local == tmp_path / "store"
    storage.upload(run / "checkpoint.pt")

    class Failing:  # a source that breaks after its first chunk
        name = "checkpoint.pt"

        def open(self, mode):
            import io

            class Reader(io.BytesIO):
                def read(self, n=-1):
                    if self.tell():
                        raise OSError("the disk went away")
                    return super().read(2)

            return Reader(b"new bytes")

    with pytest.raises(OSError, match="went away"):
        storage.upload(Failing())
    assert (tmp_path / "store" / "checkpoint.pt").read_bytes() == b"good"
    storage.download("checkpoint.pt", tmp_path / "back" / "checkpoint.pt")
    assert (tmp_path / "back" / "checkpoint.pt").read_bytes() == b"good"
    assert not list((tmp_path / "back").glob(".*.part"))

"""A launcher owns its run: a second launch into a run directory in use is refused before
it touches anything there; a launcher killed with SIGKILL mid-run is resumed with every
step counted exactly once; bad pushes and failing actors end in a checkpoint and a clear
error, not a traceback. Real launches on an embedded local Ray."""

import json
import os
import resource
import shutil
import signal

import cv2
import numpy as np
import pytest
from skimage import data

from aec_dist.learner import checkpoint
from aec_dist.logs import read_jsonl
from aec_dist.v1 import status_pb2 as pb
from tests.ray_helpers import descendants, grpc_address, grpc_status, launch, start_launch, tiny, wait_for

pytestmark = pytest.mark.slow  # real kills and recoveries, a launch each: .ci/run's second step


def applied_steps(run_dir):
    return [r["step"] for r in read_jsonl(run_dir / "metrics.jsonl") if r.get("applied")]


def test_a_second_launch_into_a_run_directory_in_use_is_refused(tmp_path):
    first = start_launch(["--workers", "1", "--episodes", "0", "--eval-every", "0", "--run-dir", "run", *tiny()],
                         cwd=tmp_path)
    try:
        token_file = tmp_path / "run" / "grpc_token"
        wait_for(lambda: (tmp_path / "run" / "metrics.jsonl").is_file(), what="the first run to train")
        token = token_file.read_text()
        second = launch(["--workers", "1", "--episodes", "4", "--run-dir", "run", *tiny()], cwd=tmp_path, timeout=60)
        assert second.returncode == 2 and "is in use by a running launch (pid" in second.stderr, second.stderr
        assert token_file.read_text() == token  # the first run can still be stopped with its token
    finally:
        first.send_signal(signal.SIGINT)
        out, _ = first.communicate(timeout=120)
    assert first.returncode == 0, out


def test_resume_after_the_launcher_is_killed_counts_every_step_once(tmp_path, status_stub):
    run_dir = tmp_path / "run"
    killed = start_launch(["--workers", "2", "--episodes", "0", "--eval-every", "0", "--checkpoint-every", "40",
                           "--run-dir", "run", *tiny()], cwd=tmp_path)
    try:
        # killed after its second checkpoint, with steps logged past it
        wait_for(lambda: (run_dir / "checkpoint.pt").is_file() and checkpoint.load(run_dir).version >= 80
                 and len(applied_steps(run_dir)) >= checkpoint.load(run_dir).version + 10,
                 what="a checkpoint at version 80 and steps past it")
    finally:
        killed.kill()  # SIGKILL: no final checkpoint, no cleanup
        killed.communicate(timeout=60)
    saved = checkpoint.load(run_dir)
    before = applied_steps(run_dir)
    assert max(before) > saved.counters["episodes"]  # steps the resumed run must not count twice
    target = saved.counters["episodes"] + 60
    flags = tiny()
    # tests every 40 now: those due at 40 and 80 are missing from the log (as if lost with the
    # kill, running when it came), so the run tests at once, not at the next 40
    resumed = start_launch(["--workers", "2", "--episodes", "0", "--eval-every", "40", "--checkpoint-every", "1000",
                            "--run-dir", "run", "--resume", "run", *flags], cwd=tmp_path)
    stub = status_stub(grpc_address(flags))
    try:
        wait_for(lambda: (st := grpc_status(stub)) and st.episodes >= target and st.latest_test.available,
                 what="the resumed run to train on and test")
        history = stub.GetHistory(pb.GetHistoryRequest(), timeout=10)
    finally:
        resumed.send_signal(signal.SIGINT)
        out, _ = resumed.communicate(timeout=120)
    assert resumed.returncode == 0, out
    final = checkpoint.load(run_dir)
    steps = applied_steps(run_dir)
    assert steps == list(range(1, final.counters["episodes"] + 1))  # every step, exactly once, in order
    applied_after = sum(1 for r in read_jsonl(run_dir / "metrics.jsonl")
                        if r.get("applied") and r["step"] > saved.counters["episodes"])
    assert final.version == saved.version + applied_after
    rolled_back = [r["step"] for r in read_jsonl(run_dir / "metrics.rolled_back.jsonl") if r.get("applied")]
    assert rolled_back and min(rolled_back) > saved.counters["episodes"]  # kept aside, not deleted
    episodes = [p.episode for p in history.losses]
    assert episodes and episodes == sorted(set(episodes))  # the curve has no step twice either
    assert "resumed from" in out
    tested = [r["step"] for r in read_jsonl(run_dir / "metrics.jsonl") if "errors/test_pan" in r]
    assert tested and tested[0] < (saved.counters["episodes"] // 40 + 1) * 40, (tested, saved.counters)


def test_an_oversized_gradient_is_dropped_and_the_weights_stay_trainable(tmp_path):
    """A finite gradient so large its square overflows float32 would freeze Adam's state;
    it is dropped (reason too_large), reported, and the run goes on."""
    import ray

    from aec_dist.config import Config
    from aec_dist.interfaces import Push
    from aec_dist.learner.networks import AECNet
    from aec_dist.param_server import actor as ps_actor

    ray.init(address="local", num_cpus=1, include_dashboard=False, logging_level="ERROR", namespace="aec_dist_test")
    try:
        config = Config(run_dir=str(tmp_path / "run"), tensorboard=False)
        actor = ps_actor.create(config, "guard", "", ray.get_runtime_context().get_node_id())
        n = AECNet().n_params
        empty = dict(magno=np.zeros((1, 2, 12, 32, 32), np.uint8), actions=np.zeros((1, 3), np.int64),
                     rewards=np.zeros((1, 3), np.float32))
        tag, _ = ray.get(actor.latest.remote())
        huge = np.full(n, 1e-3, np.float32)
        huge[7] = 3e19
        reply = ray.get(actor.push.remote(Push(worker=0, base=tag, gradient=huge, **empty)))
        assert (reply.applied, reply.reason) == (False, "too_large")
        reply = ray.get(actor.push.remote(Push(worker=0, base=tag, gradient=np.full(n, 1e-3, np.float32), **empty)))
        assert reply.applied
        weights = ray.get(ray.get(actor.latest.remote())[1][0]).flat
        assert np.isfinite(weights).all()
        status = ray.get(actor.status.remote())
        assert status.updates_dropped["too_large"] == 1 and status.weight_version == 1
        ray.kill(actor)
    finally:
        ray.shutdown()


def test_a_worker_that_fails_at_start_ends_the_run_with_a_clear_error_and_a_checkpoint(tmp_path):
    """Stimuli that the launcher found but a worker cannot (as on a node without the
    folder): the workers' start fails; the run says so, exits 1 and keeps a checkpoint."""
    stimuli = tmp_path / "pictures"
    stimuli.mkdir()
    for name in ("astronaut", "coffee"):
        cv2.imwrite(str(stimuli / f"{name}.png"), getattr(data, name)()[:, :, ::-1])
    proc = start_launch(["--workers", "1", "--episodes", "0", "--eval-every", "0", "--stimuli", str(stimuli),
                         "--run-dir", "run", *tiny()], cwd=tmp_path)
    try:
        # The token is written once the inputs are checked, seconds before any actor starts.
        wait_for(lambda: (tmp_path / "run" / "grpc_token").is_file(), what="the inputs to be checked")
        shutil.rmtree(stimuli)
        out, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out
    assert "error: an actor of the run failed" in out and "pictures" in out, out
    assert 'aec_dist/launch.py", line' not in out, out  # the launcher itself did not crash (Ray shows the actor's)
    assert f"continue with --resume {tmp_path / 'run'}" in out, out
    assert checkpoint.load(tmp_path / "run").version == 0


def test_a_full_disk_while_checkpointing_keeps_the_last_checkpoint_and_says_so(tmp_path, status_stub):
    """The parameter server's files may not grow past 8 MB (RLIMIT_FSIZE: writes fail as on
    a full disk): the 13.5 MB checkpoint fails, the previous one stays loadable, the status
    says so, training goes on, and the launch ends with an error instead of a false claim."""
    run_dir = tmp_path / "run"
    flags = tiny()
    proc = start_launch(["--workers", "1", "--episodes", "0", "--eval-every", "0", "--checkpoint-every", "10",
                         "--run-dir", "run", *flags], cwd=tmp_path)
    stub = status_stub(grpc_address(flags))
    try:
        before = wait_for(lambda: (st := grpc_status(stub)) and st.last_checkpoint.version >= 10 and st,
                          what="a first checkpoint")
        limit = 8 * 2**20
        resource.prlimit(before.server_pid, resource.RLIMIT_FSIZE, (limit, limit))
        failed = wait_for(lambda: (st := grpc_status(stub)) and st.last_checkpoint.error and st,
                          what="a checkpoint to fail")
        assert "not saved" in failed.last_checkpoint.error
        saved = checkpoint.load(run_dir)  # intact, at the version the status names
        assert saved.version == failed.last_checkpoint.version >= before.last_checkpoint.version
        wait_for(lambda: (st := grpc_status(stub)) and st.episodes > failed.episodes + 5,
                 what="training to go on")
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "the final checkpoint failed" in out, out
    assert checkpoint.load(run_dir).version == saved.version


def test_a_killed_evaluator_comes_back_and_evaluations_go_on(tmp_path):
    run_dir = tmp_path / "run"
    proc = start_launch(["--workers", "1", "--episodes", "0", "--eval-every", "5", "--run-dir", "run", *tiny()],
                        cwd=tmp_path)

    def tests_logged():
        return [r for r in read_jsonl(run_dir / "metrics.jsonl") if "errors/test_pan" in r] \
            if (run_dir / "metrics.jsonl").is_file() else []

    try:
        wait_for(lambda: len(tests_logged()) >= 1, what="a first evaluation")
        def evaluator():  # this run's: a process of its embedded Ray, below the launcher
            return next((p for p, cmd in descendants(proc.pid).items() if cmd.startswith("ray::Evaluator")), None)

        victim = wait_for(evaluator, what="the evaluator's process")
        os.kill(victim, signal.SIGKILL)
        n = len(tests_logged())
        wait_for(lambda: len(tests_logged()) >= n + 2, what="evaluations after the kill")
        assert evaluator() not in (None, victim)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out



def test_a_full_disk_for_the_log_stops_the_run_cleanly_with_no_torn_record(tmp_path, status_stub):
    """The log (not only the checkpoint) meets a full disk (RLIMIT_FSIZE just above its size):
    the status says so, the run stops by itself with an error, the log holds only whole
    records, and no checkpoint is ahead of it."""
    run_dir = tmp_path / "run"
    flags = tiny()
    proc = start_launch(["--workers", "1", "--episodes", "0", "--eval-every", "0", "--checkpoint-every", "5",
                         "--run-dir", "run", *flags], cwd=tmp_path)
    stub = status_stub(grpc_address(flags))
    try:
        before = wait_for(lambda: (st := grpc_status(stub)) and st.last_checkpoint.version >= 5 and st,
                          what="a first checkpoint")
        limit = (run_dir / "metrics.jsonl").stat().st_size + 40_000  # ~20 more records
        resource.prlimit(before.server_pid, resource.RLIMIT_FSIZE, (limit, limit))
        failed = wait_for(lambda: (st := grpc_status(stub)) and st.writer_error and st,
                          what="the log to fail")
        assert "the run's log cannot be written" in failed.writer_error and "wait in memory" in failed.writer_error
        out, _ = proc.communicate(timeout=180)  # it stops by itself
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1 and "stopping: the run's log cannot be written" in out, out
    assert "error: the run's log could not be written" in out
    # records were waiting when the run stopped, so the final checkpoint would be ahead of the log: refused
    assert int(failed.writer_error.split("; ")[1].split(" record")[0]) >= 1
    assert "error: the final checkpoint failed (version" in out and "not saved: the log is behind" in out, out
    text = (run_dir / "metrics.jsonl").read_text()
    assert len(text) <= limit and text.endswith("\n")
    records = [json.loads(line) for line in text.splitlines()]  # every line whole
    ckpt = checkpoint.load(run_dir)
    assert ckpt.counters["episodes"] <= max(r["step"] for r in records)  # never ahead of the log


def test_a_restarted_server_that_cannot_read_its_checkpoint_fails_loudly(tmp_path, status_stub):
    """Its own checkpoint unreadable (a bad disk, no memory to load it): the restarted server
    refuses to start over (at version 0, or from an older --resume source); the run ends
    with an error naming the checkpoint, and the file is left as it was for a look."""
    run_dir = tmp_path / "run"
    flags = tiny()
    proc = start_launch(["--workers", "1", "--episodes", "0", "--eval-every", "0", "--checkpoint-every", "5",
                         "--run-dir", "run", *flags], cwd=tmp_path)
    stub = status_stub(grpc_address(flags))
    try:
        before = wait_for(lambda: (st := grpc_status(stub)) and st.last_checkpoint.version >= 5 and st,
                          what="a first checkpoint")
        damaged = (run_dir / "checkpoint.pt").read_bytes()[:1000]
        (run_dir / "checkpoint.pt").write_bytes(damaged)
        os.kill(before.server_pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, out
    assert "error: an actor of the run failed" in out and "is not a readable checkpoint" in out, out
    assert (run_dir / "checkpoint.pt").read_bytes() == damaged
    assert not (run_dir / "metrics.rolled_back.jsonl").exists()  # the log was not moved aside to start over

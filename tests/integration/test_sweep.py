"""`python -m aec_dist.sweep`: the grid, bad input, and a real tiny sweep on Ray Tune that
is stopped mid-trial (SIGINT: the trial checkpoints) and continued with --resume."""

import json
import signal
import subprocess
import sys
import time

import grpc
import pytest

from aec_dist import sweep
from aec_dist.learner import checkpoint
from aec_dist.report.sweep import SWEEP_FILE, TRIAL_FILE
from aec_dist.run import trial
from aec_dist.v1 import status_pb2_grpc as pb_grpc
from tests.ray_helpers import EMBEDDED, grpc_status, wait_for


@pytest.mark.parametrize("args, message", [
    (["--seeds", "one"], "--seeds must be numbers"),
    (["--grid", "nosuch=1"], "not a config field"),
    (["--grid", "seed=1,2"], "use --seeds"),
    (["--grid", "workers=0"], "bad value '0'"),
    (["--grid", "reward_scale"], "FIELD=V1,V2"),
    (["--cross-stimuli", "/no/such/folder"], "--cross-stimuli"),
    (["--grid", "stimuli=/no/such/folder"], "/no/such/folder"),
    (["--stimuli", "/no/such/folder"], "/no/such/folder"),
])
def test_bad_input_is_a_clear_error_before_anything_starts(tmp_path, capsys, args, message):
    assert sweep.main(["--sweep-dir", str(tmp_path / "s"), *args]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s" / SWEEP_FILE).exists()


def test_resume_needs_a_sweep_and_nothing_else(tmp_path, capsys):
    assert sweep.main(["--resume", str(tmp_path)]) == 2
    assert "not a sweep directory" in capsys.readouterr().err
    (tmp_path / SWEEP_FILE).write_text("{}")
    assert sweep.main(["--resume", str(tmp_path), "--episodes", "5"]) == 2
    assert "drop --episodes" in capsys.readouterr().err
    assert sweep.main(["--sweep-dir", str(tmp_path)]) == 2  # a new sweep never overwrites one
    assert "--resume" in capsys.readouterr().err


@pytest.mark.slow
def test_a_stopped_sweep_keeps_its_trials_episodes_and_continues_without_redoing_finished_ones(tmp_path):
    sweep_dir = tmp_path / "sweep"
    trials = sweep_dir / "trials"
    first, second = trials / "reward-new_seed-1", trials / "reward-new_seed-2"
    cmd = [sys.executable, "-m", "aec_dist.sweep"]
    # no periodic checkpoint: whatever the second trial keeps, its stop wrote
    proc = subprocess.Popen(
        [*cmd, "--sweep-dir", str(sweep_dir), "--seeds", "1-2", "--workers", "1", "--episodes", "40",
         "--eval-every", "0", "--eval-stimuli", "1", "--eval-large-stimuli", "1", "--protocol-stimuli", "1",
         "--checkpoint-every", "100000",
         "--max-concurrent", "1", "--batch-size", "50", "--no-tensorboard", *EMBEDDED],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_for(lambda: (second / trial.GRPC_ADDRESS_FILE).is_file() or proc.poll() is not None,
                 what="the second trial's start")
        assert proc.poll() is None, proc.stdout.read()  # (the sweep did not end early)
        assert (first / TRIAL_FILE).is_file()  # one at a time: the first trial has finished
        # while it trains, a trial is a normal run: its status answers over gRPC
        address = (second / trial.GRPC_ADDRESS_FILE).read_text().strip()
        with grpc.insecure_channel(address) as channel:
            stub = pb_grpc.StatusServiceStub(channel)
            status = wait_for(lambda: (s := grpc_status(stub)) is not None and s.episodes >= 3 and s,
                              what="the second trial's third episode")
        assert (status.config["seed"], status.config["reward"]) == ("2", "new"), status
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 1, out
    assert "stopping the running trials" in out
    assert "continue with: python -m aec_dist.sweep --resume" in out
    assert not (second / TRIAL_FILE).exists(), "the second trial was to be stopped mid-run"
    # the stop wrote the trial's checkpoint: no episode it had trained is lost
    logged = [json.loads(line) for line in (second / "metrics.jsonl").read_text().splitlines()]
    saved = checkpoint.load(second).counters["episodes"]
    assert saved >= max(status.episodes, *(r["step"] for r in logged if r.get("applied"))), saved
    kept = {p: p.stat().st_mtime_ns for p in first.iterdir()}
    interrupted = time.time()

    resumed = subprocess.run([*cmd, "--resume", str(sweep_dir)], cwd=tmp_path, capture_output=True, text=True,
                             timeout=300)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert {p: p.stat().st_mtime_ns for p in first.iterdir()} == kept  # not redone, not touched
    assert "trial reward-new_seed-2: status on grpc://" in resumed.stdout
    # the second trial continued from its checkpoint: its first episodes were logged before the
    # interrupt, and the resumed run logged only episodes after the checkpoint's (from scratch,
    # it would log episode 1 again)
    episodes = [json.loads(line) for line in (second / "metrics.jsonl").read_text().splitlines()]
    # (a push that arrived after the stop is logged as dropped, at the count it did not raise)
    episodes = [(r["step"], r["time"]) for r in episodes if r.get("applied")]
    assert len({step for step, _ in episodes}) == len(episodes), "an episode was logged twice"
    assert 1 in {step for step, t in episodes if t < interrupted}
    assert all(step > saved for step, t in episodes if t > interrupted)
    assert any(t > interrupted for _, t in episodes), "the resumed trial logged no episode"
    assert "trial reward-new_seed-1:" not in resumed.stdout
    summary = json.loads((sweep_dir / "summary.json").read_text())
    assert [(t["config"]["seed"], t["config"]["reward"], t["finished"]) for t in summary["trials"]] == [
        (1, "new", True), (2, "new", True)]
    for t in summary["trials"]:
        assert t["episodes"] >= 40 and t["test_curve"]["episode"][-1] >= 40
        assert set(t["claims"]) == {"pan", "tilt", "vergence"}
        checkpoint.load(t["run_dir"])  # a normal run directory: its checkpoint continues or evaluates
    group = summary["groups"]["reward=new"]
    assert group["finished"] == 2 and group["final_test"]["pan"]["n"] == 2
    assert (sweep_dir / "report" / "index.html").is_file() and (sweep_dir / "report" / "training.png").is_file()

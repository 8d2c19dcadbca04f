"""A continued distributed run is the run it continues: its stored definition, new draws (the
same for two continuations of one checkpoint), its replay buffers; through the real entry
point on an embedded Ray. (Refusals, which start no Ray, are in tests/unit/run/test_resume.py.)"""

import json
import shutil
from pathlib import Path

import grpc
import numpy as np
import pytest
import skimage.data

from aec_dist.learner import checkpoint
from aec_dist.logs import read_jsonl
from aec_dist.run.record import current_config
from aec_dist.v1 import status_pb2 as pb
from aec_dist.v1 import status_pb2_grpc as pb_grpc
from tests.ray_helpers import Output, grpc_address, launch, start_launch, tiny, wait_for

# (a new crop every episode: 8 outcomes each, so two streams' first 4 draws coincide by chance 1 in 4096)
DEFINITION = ["--seed", "3", "--reward", "old", "--ema-decay", "0.9", "--lr-schedule", "constant",
              "--episodes-per-texture", "1"]


@pytest.fixture(scope="module")
def first(tmp_path_factory, cluster) -> Path:
    """Run A: 2 workers, 8 episodes, a definition unlike the defaults, its own stimuli."""
    cwd = tmp_path_factory.mktemp("resume")
    images = cwd / "images"
    images.mkdir()
    for name in ("astronaut.png", "coffee.png"):
        shutil.copy(Path(skimage.data.__file__).parent / name, images)
    out = launch(["--workers", "2", "--episodes", "8", "--eval-every", "0", "--checkpoint-every", "1000",
                  "--stimuli", "images", "--run-dir", "a", "--address", cluster.address, *DEFINITION, *tiny()],
                 cwd=cwd)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "continue: python -m aec_dist.launch --resume " in out.stdout
    return cwd


def draws(run_dir: Path, worker: int, n: int = 4) -> list:
    """A worker's first n episodes in a log: the crop shown and its turn (drawn from the
    worker's stream, whatever the weights do)."""
    records = [r for r in read_jsonl(run_dir / "metrics.jsonl") if r.get("worker") == worker and "episode/crop" in r]
    return [r["episode/crop"] for r in records[:n]]


@pytest.fixture(scope="module")
def continued(first, cluster) -> dict:
    """A continued twice from its checkpoint, with no definition flag: into b (its status read
    while it trains) and into c."""
    flags = ["--address", cluster.address, *tiny()]
    proc = start_launch(["--resume", "a", "--run-dir", "b", "--episodes", "16", *flags], cwd=first)
    output = Output(proc)
    token = wait_for(lambda: (first / "b" / "grpc_token").is_file() and (first / "b" / "grpc_token").read_text(),
                     what="b's token").strip()
    with grpc.insecure_channel(grpc_address(flags)) as channel:
        stub = pb_grpc.StatusServiceStub(channel)

        def status():
            try:
                s = stub.GetStatus(pb.GetStatusRequest(), timeout=5, metadata=[("authorization", f"Bearer {token}")])
            except grpc.RpcError:
                return None
            return s if s.config else None

        served = dict(wait_for(status, what="b's status").config)
    text = output.wait(timeout=300)
    assert proc.returncode == 0, text
    c = launch(["--resume", "a", "--run-dir", "c", "--episodes", "16", "--address", cluster.address, *tiny()],
               cwd=first)
    assert c.returncode == 0, c.stdout + c.stderr
    return {"served": served, "b": text}


def test_a_continuation_without_flags_keeps_the_stored_definition(first, continued):
    run = json.loads((first / "b" / "run.json").read_text())
    original = json.loads((first / "a" / "run.json").read_text())
    assert run["run_id"] == original["run_id"] and run["config"] == original["config"]  # the original definition
    (record,) = run["continuations"]
    assert record["resumed_from"] == "a" and record["version"] == 8 and record["overrides"] == {}
    assert record["changed"]["episodes"] == [8, 16] and "--resume a --run-dir b" in record["command"]
    now = current_config(run)
    images = str((first / "images").resolve())
    for config in (now, {k: v for k, v in continued["served"].items()}):
        assert (str(config["seed"]), config["reward"], str(config["ema_decay"])) == ("3", "old", "0.9")
        assert (config["lr_schedule"], config["stimuli"]) == ("constant", images)
    b = checkpoint.load(first / "b")
    assert b.config.lr_schedule == "constant"
    assert b.version == 16 == b.counters["episodes"] and b.adam["step"] == 16  # versions, counters and Adam go on
    assert "resumed from" in continued["b"] and "continue: python -m aec_dist.launch --resume" in continued["b"]


def test_a_continuation_draws_new_episodes_and_two_continuations_the_same(first, continued):
    # How many of a run's episodes each worker plays is the scheduler's, so each worker's
    # streams are compared over the episodes every run has of it (8 in each, 2 workers).
    # Replayed streams would make a and b equal for every worker; new ones differ by chance
    # only with probability 1/8 per episode compared, so the workers are compared together.
    seen = {d: [] for d in "abc"}
    for worker in (0, 1):
        a, b, c = (draws(first / d, worker) for d in "abc")
        k = min(len(a), len(b), len(c))
        assert k >= 1, (worker, a, b, c)
        assert b[:k] == c[:k], (worker, b, c)
        for d, x in zip("abc", (a, b, c)):
            seen[d] += x[:k]
    assert len(seen["a"]) >= 4, seen
    assert seen["a"] != seen["b"], seen


def test_the_replay_buffers_travel_with_the_checkpoint(first, continued):
    a = checkpoint.load(first / "a")
    assert sorted(a.replay) == [0, 1]
    assert sum(len(s["actions"]) for s in a.replay.values()) == 10 * a.counters["episodes"]
    b = checkpoint.load(first / "b")
    for worker in (0, 1):  # b's buffers hold a's transitions and b's own after them
        n = len(a.replay[worker]["actions"])
        np.testing.assert_array_equal(b.replay[worker]["magno"][:n], a.replay[worker]["magno"])
        assert len(b.replay[worker]["actions"]) > n

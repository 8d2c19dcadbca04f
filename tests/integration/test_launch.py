"""`python -m aec_dist.launch` end to end: on an embedded local Ray (no cluster running) where
that is what is tested, else on one cluster the module shares."""

import json
import os
import re

import numpy as np
import pytest

from aec_dist.config import Config
from aec_dist.learner import checkpoint
from aec_dist.learner.optimiser import lr_factor_at
from aec_dist.learner.trainer import Trainer
from aec_dist.logs import read_jsonl
from aec_dist.param_server.policy import staleness_bound
from aec_dist.run.placement import LaunchError, with_learner_device
from tests.ray_helpers import launch, tiny


def test_embedded_run_to_completion(tmp_path):
    flags = [f for f in tiny() if f != "--no-tensorboard"] + ["--eval-large-stimuli", "2"]
    out = launch(["--workers", "2", "--episodes", "24", "--eval-every", "12", "--run-dir", "run", *flags],
                 cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "started an embedded local Ray" in out.stdout
    # the final test is the large one, with its interval (two stimuli x the paper's 16 starts here)
    assert re.search(r"^final test error \(large test: 2 stimuli x 16 starts, averaged weights; 90 % interval\): pan "
                     r"\d+\.\d+ \[\d+\.\d\d, \d+\.\d\d\]", out.stdout, re.M), out.stdout
    # quiet: nothing from gRPC's C core, no deprecation warnings; progress with elapsed time and ETA
    combined = out.stdout + out.stderr
    assert "fork_posix" not in combined and "Warning" not in combined, combined
    progress = [line for line in out.stdout.splitlines() if "] episodes " in line]
    assert progress and all(re.match(r"\[ *\d+\.\d min, ETA (\d+\.\d min|-)\] episodes", p) for p in progress)
    assert re.search(r"^done: 24 episodes in \d+\.\d min .* Next: python -m aec_dist.evaluate ", out.stdout, re.M)
    ckpt = checkpoint.load(tmp_path / "run")
    assert ckpt.version == 24 and ckpt.counters["episodes"] == 24 and ckpt.counters["updates_applied"] == 24
    records = list(read_jsonl(tmp_path / "run" / "metrics.jsonl"))
    applied = [r for r in records if r.get("applied")]
    assert len(applied) == 24 and {r["worker"] for r in applied} == {0, 1}
    assert all(0 <= r["perf/staleness"] <= staleness_bound(Config().max_staleness, 2) for r in applied)
    assert all("losses/ae_magno" in r and "errors/train_pan" in r for r in applied)
    # the rate each update had, by the default schedule (cosine over 5 000: from 1 to just below here)
    assert all(r["grads/lr_factor"] == pytest.approx(lr_factor_at(Config(), r["version"])) for r in applied)
    assert applied[0]["grads/lr_factor"] == 1.0 > applied[-1]["grads/lr_factor"] > 0.99
    tests = [r for r in records if "errors/test_vergence" in r]
    assert len(tests) == 2 and tests[0]["step"] >= 12 and tests[-1]["eval/version"] == 24  # periodic + final
    large = [r for r in records if "errors/large_test_vergence" in r]
    assert [r["step"] for r in large] == [24] and large[0]["eval/large"] == 1  # the final large test
    # split over the two evaluators (the run's 2 workers' CPUs are idle then), the same as one process's test
    from aec_dist.learner.agent import Agent
    from aec_dist.learner.evaluation import test_error
    from aec_dist.sim.env import BinocularHeadEnv

    assert large[0]["eval/parts"] == 2
    env = BinocularHeadEnv(ckpt.config)
    try:
        serial = test_error(env, Agent.from_weights(ckpt.averaged), n_stimuli=2, distance=ckpt.config.eval_distance)
    finally:
        env.close()
    assert all(large[0][f"errors/large_test_{j}"] == serial[j] for j in ("pan", "tilt", "vergence"))
    # each test's cost is logged; the final periodic test is read off the large one's runs: no cost of its own
    assert tests[0]["perf/eval_cpu_s"] > 0 and large[0]["perf/eval_cpu_s"] > 0 and tests[-1]["perf/eval_cpu_s"] == 0
    assert all(0 <= r["errors/test_pan_ci_lo"] <= r["errors/test_pan"] <= r["errors/test_pan_ci_hi"] for r in tests)
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["config"]["workers"] == 2
    # TensorBoard: a view of the same numbers, tags grouped by prefix
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "run" / "tensorboard"))
    events.Reload()
    tags = set(events.Tags()["scalars"])
    assert {"losses/ae_parvo", "errors/train_pan", "errors/test_vergence", "perf/staleness", "grads/lr_factor"} <= tags
    assert {t.split("/")[0] for t in tags} <= {"losses", "errors", "rewards", "perf", "eval", "grads", "episode"}


def test_with_no_address_a_launch_joins_the_running_cluster_else_starts_its_own(tmp_path, bystander_cluster):
    """As a user types it (no --address): the session's bystander cluster (0 CPUs) is joined,
    and the launch says it cannot place its workers there; with none running, it starts
    an embedded Ray. (RAY_ADDRESS names the bystander, as on a cluster's node: Ray's own
    search would join whichever Ray this machine started last, a user's run included.)"""
    env = {**os.environ, "RAY_ADDRESS": bystander_cluster.address} if bystander_cluster else None
    out = launch(["--workers", "1", "--episodes", "2", "--eval-every", "0", "--run-dir", "run", *tiny()],
                 cwd=tmp_path, embedded=False, timeout=180, env=env)
    if bystander_cluster is None:
        assert out.returncode == 0 and "started an embedded local Ray (no cluster was running)" in out.stdout, out
    else:
        assert out.returncode == 2, out.stdout + out.stderr
        assert "joined the running Ray cluster, but cannot place 1 workers: the cluster has 0 CPUs" in out.stderr


@pytest.mark.parametrize("mode,shards", [("gradients", 1), ("learner", 1), ("gradients", 3)],
                         ids=["gradients", "learner", "gradients-3-shards"])
def test_one_worker_without_staleness_equals_the_single_process_trainer(tmp_path, cluster, mode, shards):
    """The synchronous limit of the asynchronous scheme: bit-identical weights, whether the
    worker computes the gradient or the learner does (on the batch the worker drew), and
    with the weights and Adam split over three shards."""
    flags = ["--address", cluster.address, "--workers", "1", "--max-staleness", "0", "--episodes", "5",
             "--eval-every", "0", "--seed", "7",
             "--mode", mode, "--shards", str(shards), "--precision", "fp32", "--run-dir", "run", *tiny()]
    out = launch(flags, cwd=tmp_path)
    assert out.returncode == 0, out.stdout + out.stderr
    if mode == "learner":  # the learner computes every update: never stale, its timings, none of a worker's
        # (that it learns at the default batch over 200 episodes: python -m experiments.learner_mode)
        assert "learner backlog" in out.stdout and "staleness mean" not in out.stdout
        assert "updates on cpu " in out.stdout  # no GPU here: --learner-device auto resolves to the CPU
        applied = [r for r in read_jsonl(tmp_path / "run" / "metrics.jsonl") if r.get("applied")]
        assert len(applied) == 5 and all(r["perf/staleness"] == 0 for r in applied)
        assert all("perf/learner_update_s" in r and "perf/queue_s" in r and "perf/acting_lag" in r for r in applied)
        assert not any("perf/gradient_s" in r for r in applied)
    distributed = checkpoint.load(tmp_path / "run")
    trainer = Trainer(Config(seed=7, batch_size=20, buffer_size=100, torch_threads=1, precision="fp32"))
    try:
        for _ in range(5):
            trainer.train_episode()
        np.testing.assert_array_equal(distributed.weights, trainer.flat)
        assert distributed.version == trainer.version == 5
    finally:
        trainer.close()


@pytest.mark.parametrize("flags,code,message", [
    (["--workers", "3"], 2, "started an embedded local Ray (--address local), but cannot place 3 workers: the cluster "
                            "has 2 CPUs"),
    (["--workers", "3", "--wait-for-nodes", "--placement-timeout-s", "3"], 1,
     "could not place 3 workers within 3 s"),  # waited for nodes that never came
])
def test_a_run_the_cluster_cannot_hold_is_a_clear_error(tmp_path, flags, code, message):
    """(Bad input found before Ray starts: tests/unit/test_launch_inputs.py.) Refused with
    nothing of the run written (no token file); with --wait-for-nodes, after the wait."""
    out = launch([*flags, "--episodes", "4", "--run-dir", "run", *tiny()], cwd=tmp_path, timeout=120)
    assert out.returncode == code, out.stdout + out.stderr
    assert message in out.stderr
    if code == 2:
        assert out.stderr.count("error:") == 1 and not (tmp_path / "run" / "grpc_token").exists()


def test_the_learner_device_is_resolved_for_the_launchers_node():
    """auto: cuda only where the node has a GPU in Ray and torch sees CUDA; cuda where
    either is missing: refused, saying which."""
    import torch

    learner = Config(mode="learner")
    assert with_learner_device(learner, node_gpus=0).learner_device == "cpu"
    assert with_learner_device(Config(), node_gpus=1).learner_device == "auto"  # gradients mode: no learner
    assert with_learner_device(learner.replace(learner_device="cpu"), node_gpus=1).learner_device == "cpu"
    with pytest.raises(LaunchError, match="this node has no GPU in Ray"):
        with_learner_device(learner.replace(learner_device="cuda"), node_gpus=0)
    cuda = torch.cuda.is_available()
    assert with_learner_device(learner, node_gpus=1).learner_device == ("cuda" if cuda else "cpu")
    if not cuda:  # this machine: Ray counting a GPU that this torch cannot use
        with pytest.raises(LaunchError, match="sees no CUDA device"):
            with_learner_device(learner.replace(learner_device="cuda"), node_gpus=1)

"""One trial of a sweep, in Ray Tune's trial actor: its run from start (or its checkpoint) to
the final evaluation, the same sequence as a launch, then the paper's protocol and the tests on
other stimuli, its result in trial.json. `aec_dist.sweep` (the command line) makes the grid."""

from __future__ import annotations

import json
import time
from pathlib import Path

from aec_dist.config import Config, worker_cpus
from aec_dist.hardware import machine
from aec_dist.interfaces import Status
from aec_dist.param_server.modes import mode_of
from aec_dist.report.sweep import TRIAL_FILE
from aec_dist.run.console import Console
from aec_dist.run.driver import RunFailed, grpc_host, serve_status, train
from aec_dist.run.inputs import RunDirLock, absolute_paths
from aec_dist.run.launcher import Launcher
from aec_dist.run.resume import Continuation
from aec_dist.sim.head import JOINTS
from aec_dist.tokens import resolve_token

GRPC_ADDRESS_FILE = "grpc_address"
STOP_FILE = "stop_requested"
"""Written in the sweep's directory by a stopped sweep: its trials see it at their next poll and stop."""
BUILTIN = "builtin"
"""--cross-stimuli's name for the photos bundled with scikit-image."""
REPORT_EVERY_S = 10.0


def trial_config(base: Config, trial: dict, sweep_dir: Path) -> Config:
    """A trial's run: its overrides, its own run directory and gRPC port, absolute paths."""
    return absolute_paths(base.replace(**trial["overrides"], run_dir=str(sweep_dir / "trials" / trial["name"]),
                                              grpc_address=f"{grpc_host(base.grpc_address)}:0"))


def trial_cpus(config: Config) -> list[dict]:
    learner, gpus = mode_of(config).server_cpus(config), mode_of(config).server_gpus(config)
    return ([{"CPU": worker_cpus(config.cpus_per_worker)}] * config.workers
            + ([{"CPU": learner} | ({"GPU": gpus} if gpus else {})] if learner else []))


def run_trial(params: dict) -> None:
    import ray
    from ray import tune

    from aec_dist.learner import checkpoint

    cfg = Config.from_stored(params["configs"][params["trial"]])[0]
    run_dir = Path(cfg.run_dir)
    done_file = run_dir / TRIAL_FILE
    if done_file.is_file():  # finished before an interruption that Tune did not see end
        tune.report(_final_metrics(json.loads(done_file.read_text())))
        return
    if stop_file(cfg).is_file():  # (an error, so that --resume runs it)
        raise RuntimeError(f"trial {run_dir.name} not started: the sweep was stopped")
    run_dir.mkdir(parents=True, exist_ok=True)
    continuation = None
    if (run_dir / checkpoint.FILE_NAME).is_file():  # an interrupted trial continues, with its stored definition
        cfg = cfg.replace(resume=str(run_dir))
        continuation = Continuation(config=cfg, checkpoint=checkpoint.load(run_dir), source=str(run_dir),
                                    command=f"python -m aec_dist.sweep (trial {run_dir.name} restored)")
    lock = RunDirLock(cfg.run_dir)
    try:
        result = _train(cfg, ray.util.get_current_placement_group(), continuation)
        # (a sweep made before --cross-test-stimuli, restored with its stored space, tests as many as its large test)
        cross_n = params.get("cross_test_stimuli", cfg.eval_large_stimuli)
        result.update(protocol(cfg, params["protocol_stimuli"], params["cross_stimuli"], cross_n,
                               final_test=result.get("final_test")), machine=machine())
        done_file.write_text(json.dumps(result) + "\n")
    finally:
        lock.release()
    tune.report(_final_metrics(result))


def _train(cfg: Config, reserved, continuation: Continuation | None) -> dict:
    """The trial's run, from start (or its checkpoint) to the final evaluation: the same
    sequence as a launch (run.driver), its status on gRPC, its progress reported to Tune."""
    from ray import tune

    run_dir = Path(cfg.run_dir)
    launcher = Launcher(cfg, reserved=reserved, continuation=continuation,
                        command=f"python -m aec_dist.sweep (trial {run_dir.name})")
    console = Console()
    status_server, address = serve_status(launcher, cfg, resolve_token(cfg.run_dir))
    (run_dir / GRPC_ADDRESS_FILE).write_text(address + "\n")
    console.line(f"trial {run_dir.name}: status on grpc://{address}")
    last = [0.0]

    def on_status(status: Status) -> None:
        if stop_file(cfg).is_file():  # the sweep was stopped: a stop as a launch's, with its checkpoint
            launcher.request_stop("the sweep was stopped")
        elif time.time() - last[0] >= REPORT_EVERY_S:
            last[0] = time.time()
            tune.report(_progress_metrics(status))

    try:
        outcome = train(launcher, console, on_status)
    except RunFailed as e:  # Tune retries it (on --resume) from the checkpoint
        raise RuntimeError(f"trial {run_dir.name} failed: {e.what}") from e
    finally:
        status_server.stop()
    if not outcome.completed or not outcome.final_test:
        raise RuntimeError(f"trial {run_dir.name} " + (f"stopped before its end ({launcher.run.stop_reason})"
                                                       if not outcome.completed else "had no final evaluation"))
    episodes = launcher.run.status.episodes
    return {"name": run_dir.name, "episodes": episodes, "version": outcome.checkpoint["version"],
            "final_test": slim_test(outcome.final_test), "train_s": outcome.elapsed,
            "episodes_per_s": (episodes - outcome.first_episodes) / max(outcome.elapsed, 1e-9)}


def slim_test(test: dict) -> dict:
    """A test result without its runs (every run's error stays in the trial's tests.jsonl)."""
    out = {k: v for k, v in test.items() if k not in ("final", "raw")}
    if "raw" in test:
        out["raw"] = slim_test(test["raw"])
    return out


def protocol(cfg: Config, n_stimuli: int, cross_stimuli: str, cross_test_stimuli: int,
             final_test: dict | None = None) -> dict:
    """The paper's claims on the trial's final weights (the tested policy's: averaged with
    --ema-decay; n_stimuli 0: none; the test's numbers from the trial's final large test,
    not made again), the protocol's sets as the figures draw them, and the test on other
    stimulus sets (generalisation) if given; on the nominal head, as aec_dist.evaluate."""
    from aec_dist.learner import checkpoint
    from aec_dist.report.protocol import claims, run_protocol, run_test, summaries

    ckpt = checkpoint.load(cfg.run_dir)
    weights, kind = ckpt.tested_weights()
    config = cfg.replace(tensorboard=False)
    out: dict = {"protocol_stimuli": n_stimuli}
    if n_stimuli:
        results = run_protocol(config, weights, n_stimuli, test=final_test if final_test and "stats" in final_test
                               and final_test.get("weights") == kind else None)
        out["claims"], out["sets"] = claims(results), summaries(results)
    tests = []
    for other in cross_sets(cross_stimuli):
        test = run_test(config.replace(stimuli="" if other == BUILTIN else other), weights, cross_test_stimuli)
        tests.append({"stimuli": "built-in" if other in (BUILTIN, "") else other, **slim_test(test)})
    if tests:  # (cross_test: the first, as the records before several sets were possible have it)
        out.update(cross_test=tests[0], cross_tests=tests)
    return out


def cross_sets(cross_stimuli: str) -> list[str]:
    """--cross-stimuli's sets: comma-separated --stimuli values (folders, sources, mixtures)."""
    return [part.strip() for part in cross_stimuli.split(",") if part.strip()]


def _progress_metrics(status: Status) -> dict:
    metrics = {"episodes": status.episodes, "version": status.weight_version,
               "episodes_per_s": status.throughput.episodes_per_s, "finished": False}
    if status.latest_test.available:
        metrics.update({f"errors/test_{j}": getattr(status.latest_test, j) for j in JOINTS})
    return metrics


def _final_metrics(result: dict) -> dict:
    metrics = {"episodes": result["episodes"], "version": result["version"], "finished": True,
               "episodes_per_s": result["episodes_per_s"]}
    metrics.update({f"errors/test_{j}": result["final_test"][j] for j in JOINTS if result.get("final_test")})
    metrics.update({f"cross/test_{j}": result["cross_test"][j] for j in JOINTS if result.get("cross_test")})
    return metrics


def stop_file(cfg: Config) -> Path:
    return Path(cfg.run_dir).parent.parent / STOP_FILE  # a trial runs in SWEEP_DIR/trials/<name>

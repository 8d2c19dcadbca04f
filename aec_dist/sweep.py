"""A grid of training runs on Ray Tune: seeds x rewards x any config field.

    python -m aec_dist.sweep --sweep-dir DIR [--seeds 1-5] [--reward new old]
                             [--grid FIELD=V1,V2 ...] [--cross-stimuli SET[,SET]] [--max-concurrent K]
                             [--protocol-stimuli N] [any launch flag: --episodes, --stimuli, --workers ...]
    python -m aec_dist.sweep --resume DIR

Each trial is a full run (parameter server, workers, evaluator) in DIR/trials/<name>: a
normal run directory (`aec_dist.launch --resume`, `aec_dist.evaluate` and, while it
trains, `aec_dist.status --address $(cat DIR/trials/<name>/grpc_address)` work on it).
Its CPUs are a Ray Tune placement group (one bundle per worker, and the learner's in
learner mode), so as many trials train at once as the cluster holds. After training each
trial runs the whole SPEC §9 protocol on its weights (the paper's claims as numbers) and,
with --cross-stimuli, the large test on other stimulus sets (a folder, a source, the
built-in photos), each in trial.json's cross_tests. A sweep stopped with
Ctrl-C (or SIGTERM) stops its running trials as a launch does: each writes its checkpoint
at the episode it stopped (a second Ctrl-C stops at once, losing the episodes since each
trial's last periodic checkpoint). It continues with --resume: finished trials are kept,
the others continue from their checkpoint. The sweep writes DIR/summary.json and
DIR/report/index.html.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import signal
import sys
import time
from pathlib import Path

from aec_dist.run.cluster import quiet_grpc

quiet_grpc()  # before anything below imports grpc

from aec_dist.config import Config, ConfigError
from aec_dist.flags import build_parser, config_from_args, typed_values
from aec_dist.learner.checkpoint import CheckpointError
from aec_dist.learner.precision import PrecisionError
from aec_dist.redaction import redacted_uri
from aec_dist.report.sweep import SWEEP_FILE, table, write_summary
from aec_dist.run.cluster import connect
from aec_dist.run.grid import PER_TRIAL, SweepError, parse_grid, parse_seeds, trials
from aec_dist.run.inputs import absolute_paths, check_inputs, reads_need_the_token_beyond_loopback
from aec_dist.run.placement import LaunchError, with_learner_device
from aec_dist.run.trial import BUILTIN, STOP_FILE, cross_sets, run_trial, trial_config, trial_cpus
from aec_dist.sim.stimuli import StimulusError, StimulusSet, absolute_spec


# --- the sweep (the driver) ---
@contextlib.contextmanager
def stopping_trials_gracefully(sweep_dir: Path):
    """The first SIGINT/SIGTERM writes the stop file (each running trial checkpoints and
    ends, a pending one does not start, and fit() returns); a second one interrupts at once.
    Tune's own SIGINT handler is off: it ends trials without their checkpoint."""
    marker = sweep_dir / STOP_FILE
    marker.unlink(missing_ok=True)  # (a resumed sweep's)
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def on_signal(signum, frame):
        if marker.is_file():
            raise KeyboardInterrupt
        marker.write_text(f"{signal.Signals(signum).name} {time.strftime('%Y-%m-%dT%H:%M:%S')}\n")
        print(f"aec_dist sweep: {signal.Signals(signum).name}: stopping the running trials, each with its "
              "checkpoint (again to stop at once)", file=sys.stderr, flush=True)

    tune_handler = os.environ.get("TUNE_DISABLE_SIGINT_HANDLER")
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    for s in old:
        signal.signal(s, on_signal)
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
        if tune_handler is None:
            del os.environ["TUNE_DISABLE_SIGINT_HANDLER"]
        else:
            os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = tune_handler


def tuner(sweep_dir: Path, spec: dict, restore: bool):
    from ray import tune

    def resources(params: dict):
        return tune.PlacementGroupFactory([{}] + trial_cpus(Config.from_stored(params["configs"][params["trial"]])[0]),
                                          strategy="PACK")

    trainable = tune.with_resources(run_trial, resources)
    base = Config.from_stored(spec["base"])[0]
    # the trial's name is the one varied parameter (Tune's table shows it); its config is looked up
    space = {"trial": tune.grid_search([t["name"] for t in spec["trials"]]),
             "configs": {t["name"]: trial_config(base, t, sweep_dir).persistable() for t in spec["trials"]},
             "protocol_stimuli": spec["protocol_stimuli"], "cross_stimuli": spec["cross_stimuli"],
             "cross_test_stimuli": spec.get("cross_test_stimuli", base.eval_large_stimuli)}
    if restore:
        return tune.Tuner.restore(str(sweep_dir / "tune"), trainable, resume_unfinished=True, resume_errored=True,
                                  param_space=space)
    return tune.Tuner(trainable, param_space=space, run_config=tune.RunConfig(
        name="tune", storage_path=str(sweep_dir), verbose=1),
        tune_config=tune.TuneConfig(max_concurrent_trials=spec["max_concurrent"] or None,
                                    trial_name_creator=lambda t: t.config["trial"],
                                    trial_dirname_creator=lambda t: t.config["trial"]))


def _parser():
    fields = [f.name for f in dataclasses.fields(Config) if f.name not in PER_TRIAL]
    parser = build_parser("python -m aec_dist.sweep", __doc__.strip().splitlines()[0], fields)
    sweep = parser.add_argument_group("sweep")
    sweep.add_argument("--sweep-dir", default="runs/sweep", help="the sweep's directory (default: runs/sweep)")
    sweep.add_argument("--seeds", default="1", help="seeds: 1-5, 1,3,7 or 1-3,8 (default: 1)")
    sweep.add_argument("--reward", nargs="+", choices=["new", "old"], default=["new"], dest="rewards",
                       help="rewards (default: new)")
    sweep.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2",
                       help="another axis over any config field (repeatable)")
    sweep.add_argument("--cross-stimuli", default="", metavar="SET[,SET]",
                       help="also test each trial on these stimulus sets (generalisation to unseen images): "
                       "folders or --stimuli sources, comma-separated ('builtin': the default photos)")
    sweep.add_argument("--cross-test-stimuli", type=int, default=20,
                       help="stimuli of each --cross-stimuli test (default 20: the periodic test's size; its sd "
                       "is ~0.1-0.2, docs/evaluation.md)")
    sweep.add_argument("--protocol-stimuli", type=int, default=20,
                       help="test stimuli of the after-training protocol (claims; default 20, the paper's; 0: none)")
    sweep.add_argument("--max-concurrent", type=int, default=0, help="trials at once (default: as the cluster holds)")
    sweep.add_argument("--resume", default="", metavar="SWEEP_DIR", dest="resume_sweep",
                       help="continue an interrupted sweep with its own settings (no other flag)")
    sweep.add_argument("--summary", default="", metavar="SWEEP_DIR",
                       help="only rewrite the summary and report of a sweep from its trials so far (no training)")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.summary:
        if not (Path(args.summary) / SWEEP_FILE).is_file():
            print(f"error: {args.summary} is not a sweep directory (no {SWEEP_FILE} in it)", file=sys.stderr)
            return 2
        summary = write_summary(Path(args.summary).absolute())
        print(table(summary) + f"{sum(t['finished'] for t in summary['trials'])} of {len(summary['trials'])} trials "
              f"finished; summary and report rewritten in {args.summary}")
        return 0
    try:
        sweep_dir, spec = _spec(args, parser, argv if argv is not None else sys.argv[1:])
    except (SweepError, ConfigError, StimulusError, CheckpointError, LaunchError, PrecisionError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    base = Config.from_stored(spec["base"])[0]
    try:
        how, dashboard = connect(base.address)
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    import ray

    try:
        return _sweep(sweep_dir, spec, base, how, dashboard)
    except KeyboardInterrupt:
        print(f"aec_dist sweep: interrupted; continue with: python -m aec_dist.sweep --resume {sweep_dir}",
              file=sys.stderr, flush=True)
        return 130
    finally:
        ray.shutdown()


def _sweep(sweep_dir: Path, spec: dict, base: Config, how: str, dashboard: str) -> int:
    """The sweep on the connected cluster: its trials on Tune, then the summary."""
    import ray

    try:  # the trials' learner device, resolved here: their reservations hold the GPU
        base = with_learner_device(base)
    except LaunchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    spec = {**spec, "base": base.persistable()}
    need = max(sum(b["CPU"] for b in trial_cpus(base.replace(**t["overrides"]))) for t in spec["trials"])
    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus < need and not base.wait_for_nodes:
        print(f"error: a trial needs {need:g} CPUs and the cluster has {cpus:g} (fewer --workers, more nodes, or "
              "--wait-for-nodes on an autoscaling cluster)", file=sys.stderr)
        return 2
    print(f"aec_dist sweep: {how}; {cpus:g} CPUs; {len(spec['trials'])} trials of {need:g} CPUs in {sweep_dir}"
          + (f"; Ray dashboard http://{dashboard}" if dashboard else ""), flush=True)
    nodes = sum(n["Alive"] for n in ray.nodes())
    if nodes > 1:  # trials write their run dirs, and look for the stop file, on the node they run on
        print(f"aec_dist sweep: {nodes} nodes: {sweep_dir} must be a disk every node sees (a shared disk), or a "
              "Ctrl-C will not reach trials on other nodes, and the summary and --resume will not find them", flush=True)
    # (a sweep stopped before Tune first saved its state starts its trials afresh)
    with stopping_trials_gracefully(sweep_dir):
        grid = tuner(sweep_dir, spec, restore=(sweep_dir / "tune").is_dir()).fit()
    summary = write_summary(sweep_dir)
    print(table(summary))
    done = sum(t["finished"] for t in summary["trials"])
    print(f"{done} of {len(summary['trials'])} trials finished; summary {sweep_dir / 'summary.json'}, report "
          f"{sweep_dir / 'report' / 'index.html'}", flush=True)
    if done < len(summary["trials"]):
        failed = [r.path for r in grid if r.error is not None]
        print(("errors in " + ", ".join(failed) + "; " if failed else "")
              + f"continue with: python -m aec_dist.sweep --resume {sweep_dir}", file=sys.stderr, flush=True)
        return 1
    return 0


def _spec(args, parser, argv: list[str]) -> tuple[Path, dict]:
    """The sweep's settings: new (written to SWEEP_DIR/sweep.json) or, with --resume, read back."""
    if args.resume_sweep:
        others = [a for a in argv if a.startswith("--") and not a.startswith("--resume")]
        if others:
            raise SweepError(f"--resume continues a sweep with its own settings: drop {' '.join(others)}")
        sweep_dir = Path(args.resume_sweep).absolute()
        if not (sweep_dir / SWEEP_FILE).is_file():
            raise SweepError(f"{args.resume_sweep} is not a sweep directory (no {SWEEP_FILE} in it)")
        return sweep_dir, json.loads((sweep_dir / SWEEP_FILE).read_text())
    sweep_dir = Path(args.sweep_dir).absolute()
    if (sweep_dir / SWEEP_FILE).is_file():
        raise SweepError(f"{args.sweep_dir} holds a sweep already: continue it with --resume {args.sweep_dir}, "
                         "or choose another --sweep-dir")
    if args.max_concurrent < 0 or args.protocol_stimuli < 0 or args.cross_test_stimuli < 1:
        raise SweepError("--max-concurrent and --protocol-stimuli must be >= 0, --cross-test-stimuli >= 1")
    for other in cross_sets(args.cross_stimuli):
        try:
            StimulusSet("" if other == BUILTIN else other)
        except StimulusError as e:
            raise SweepError(f"--cross-stimuli: {e}") from None
    base = absolute_paths(reads_need_the_token_beyond_loopback(config_from_args(args, parser),
                                                                             typed_values(args)))
    if redacted_uri(base.storage) != base.storage:  # its trials' configs are stored, so with the URI redacted
        raise SweepError(f"--storage {redacted_uri(base.storage)}: a sweep stores its trials' configurations, and "
                         "these URI options would be stored redacted: give them to the storage library instead")
    grid, seeds = parse_grid(args.grid), parse_seeds(args.seeds)
    spec = {"base": base.persistable(), "grid": {"seed": seeds, "reward": args.rewards, **grid},
            "trials": trials(seeds, args.rewards, grid),
            "cross_stimuli": ",".join(absolute_spec(o) for o in cross_sets(args.cross_stimuli)),
            "cross_test_stimuli": args.cross_test_stimuli, "protocol_stimuli": args.protocol_stimuli,
            "max_concurrent": args.max_concurrent}
    for t in spec["trials"]:  # bad input fails now, not in a trial hours later
        check_inputs(trial_config(base, t, sweep_dir))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    (sweep_dir / SWEEP_FILE).write_text(json.dumps(spec, indent=1) + "\n")
    return sweep_dir, spec


if __name__ == "__main__":
    sys.exit(main())

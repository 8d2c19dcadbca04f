"""A grid of training runs on Ray Tune: seeds x rewards x any config field.

    python -m aec_dist.sweep --sweep-dir DIR [--seeds 1-5] [--reward new old]
                             [--grid FIELD=V1,V2 ...] [--cross-stimuli DIR] [--max-concurrent K]
                             [--protocol-stimuli N] [any launch flag: --episodes, --stimuli, --workers ...]
    python -m aec_dist.sweep --resume DIR

Each trial is a full run (parameter server, workers, evaluator) in DIR/trials/<name>: a
normal run directory (`aec_dist.launch --resume`, `aec_dist.evaluate` and, while it
trains, `aec_dist.status --address $(cat DIR/trials/<name>/grpc_address)` work on it).
Its CPUs are a Ray Tune placement group (one bundle per worker, and the learner's in
learner mode), so as many trials train at once as the cluster holds. After training each
trial runs the whole SPEC §9 protocol on its weights (the paper's claims as numbers) and,
with --cross-stimuli, the test error on the other stimulus set (trained on the built-in
photos: that folder; trained on a folder: the built-in photos). An interrupted sweep
(Ctrl-C) continues with --resume: finished trials are kept, the others continue from
their last checkpoint. The sweep writes DIR/summary.json and DIR/report/index.html.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
import typing
from pathlib import Path

import numpy as np

from aec_dist import launch  # first: it sets gRPC's environment before grpc is imported
from aec_dist.config import Config, ConfigError, build_parser, config_from_args, worker_cpus
from aec_dist.hardware import machine
from aec_dist.learner.checkpoint import CheckpointError
from aec_dist.learner.update import PrecisionError
from aec_dist.sim.head import JOINTS
from aec_dist.sim.stimuli import StimulusError, StimulusSet
from aec_dist.status_service import StatusServer, resolve_token

SWEEP_FILE = "sweep.json"
TRIAL_FILE = "trial.json"
"""Written by a trial when it has finished (training, final evaluation, protocol): its results."""
GRPC_ADDRESS_FILE = "grpc_address"
BUILTIN = "builtin"
"""--cross-stimuli's name for the photos bundled with scikit-image."""
REPORT_EVERY_S = 10.0
PER_TRIAL = ("seed", "reward", "run_dir", "resume", "grpc_address", "grpc_token", "grpc_token_file", "storage",
             "storage_sync_s")
"""Config fields a sweep sets per trial, or that name one run's own place (its token, its durable copy): not
flags of a sweep."""


class SweepError(ValueError):
    pass


# --- the grid ---
def parse_seeds(text: str) -> list[int]:
    """ "1-5", "1,3,7" or "1-3,8" -> the seeds in order, without repeats."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            for s in range(int(lo), int(hi) + 1) if sep else [int(lo)]:
                if s not in seeds:
                    seeds.append(s)
    except ValueError:
        raise SweepError(f"--seeds must be numbers and ranges like 1-5 or 1,3,7, got {text!r}") from None
    if not seeds:
        raise SweepError(f"--seeds {text!r} names no seed")
    return seeds


def parse_grid(items: list[str]) -> dict[str, list]:
    """["lr=1e-4,5e-4", ...] -> {field: [typed values]}, each value checked by Config."""
    hints, names = typing.get_type_hints(Config), {f.name for f in dataclasses.fields(Config)}
    grid: dict[str, list] = {}
    for item in items:
        field, sep, values = item.partition("=")
        field = field.strip().lstrip("-").replace("-", "_")
        if not sep or not values:
            raise SweepError(f"--grid takes FIELD=V1,V2,..., got {item!r}")
        if field not in names or field in PER_TRIAL:
            raise SweepError(f"--grid {field}: not a config field a sweep can vary"
                             + (" (use --seeds / --reward)" if field in ("seed", "reward") else ""))
        grid[field] = [_typed(field, hints[field], v.strip()) for v in values.split(",")]
    return grid


def _typed(field: str, hint, text: str):
    try:
        if hint is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError
            value = text.lower() in ("true", "1")
        elif typing.get_origin(hint) is typing.Literal:
            value = text
        else:
            value = hint(text)
        Config(**{field: value})  # the field's own checks
    except (ValueError, TypeError, ConfigError) as e:
        raise SweepError(f"--grid {field}: bad value {text!r}" + (f" ({e})" if str(e) else "")) from None
    return value


def trials(seeds: list[int], rewards: list[str], grid: dict[str, list]) -> list[dict]:
    """Every combination, as {"name", "overrides"}; the name is the trial's directory."""
    combos: list[dict] = [{}]
    for field, values in [("reward", rewards), *grid.items(), ("seed", seeds)]:
        combos = [{**c, field: v} for c in combos for v in values]
    return [{"name": "_".join(f"{k}-{_slug(v)}" for k, v in c.items()), "overrides": c} for c in combos]


def _slug(value) -> str:
    return "".join(ch if ch.isalnum() or ch in ".-" else "-" for ch in str(value).rstrip("/").split("/")[-1])


def group_key(overrides: dict) -> str:
    """The trials whose results are pooled (mean and spread over seeds): all but the seed."""
    return " ".join(f"{k}={v}" for k, v in overrides.items() if k != "seed")


def trial_config(base: Config, trial: dict, sweep_dir: Path) -> Config:
    """A trial's run: its overrides, its own run directory and gRPC port, absolute paths."""
    return launch.absolute_paths(base.replace(**trial["overrides"], run_dir=str(sweep_dir / "trials" / trial["name"]),
                                              grpc_address=f"{base.grpc_address.rpartition(':')[0]}:0"))


def trial_cpus(config: Config) -> list[dict]:
    from aec_dist.param_server import server

    learner, gpus = server.learner_cpus(config), server.learner_gpus(config)
    return ([{"CPU": worker_cpus(config.cpus_per_worker)}] * config.workers
            + ([{"CPU": learner} | ({"GPU": gpus} if gpus else {})] if learner else []))


# --- one trial (runs in Ray Tune's trial actor) ---
def run_trial(params: dict) -> None:
    import ray
    from ray import tune

    from aec_dist.learner import checkpoint

    cfg = Config.from_dict(params["configs"][params["trial"]])
    run_dir = Path(cfg.run_dir)
    done_file = run_dir / TRIAL_FILE
    if done_file.is_file():  # finished before an interruption that Tune did not see end
        tune.report(_final_metrics(json.loads(done_file.read_text())))
        return
    run_dir.mkdir(parents=True, exist_ok=True)
    if (run_dir / checkpoint.FILE_NAME).is_file():
        cfg = cfg.replace(resume=str(run_dir))  # an interrupted trial continues
    lock = launch.RunDirLock(cfg.run_dir)
    try:
        result = _train(cfg, ray.util.get_current_placement_group())
        result.update(protocol(cfg, params["protocol_stimuli"], params["cross_stimuli"]), machine=machine())
        done_file.write_text(json.dumps(result) + "\n")
    finally:
        lock.release()
    tune.report(_final_metrics(result))


def _train(cfg: Config, reserved) -> dict:
    """The trial's run, from start (or its checkpoint) to the final evaluation."""
    from ray import tune

    run_dir = Path(cfg.run_dir)
    launcher = launch.Launcher(cfg, reserved=reserved)
    status_server = StatusServer(launcher, cfg.grpc_address, resolve_token(cfg.run_dir))
    start = time.time()
    try:
        status_server.start()
        address = f"{cfg.grpc_address.rpartition(':')[0]}:{status_server.port}"
        (run_dir / GRPC_ADDRESS_FILE).write_text(address + "\n")
        launcher.start()
        launcher.run.set(state="running")
        first = launcher.run.status["counters"]["episodes"]
        print(f"trial {run_dir.name}: {cfg.workers} workers, status on grpc://{address}"
              + (f", resumed at version {launcher.run.status['version']}" if cfg.resume else ""), flush=True)
        show = launch.progress_printer(cfg.log_every, start, first)
        last = [0.0]

        def on_status(status: dict) -> None:
            show(status)
            if time.time() - last[0] >= REPORT_EVERY_S:
                last[0] = time.time()
                tune.report(_progress_metrics(status))

        completed, ckpt = launch.drive(launcher, on_status)
        if not completed or not launcher.run.final_test:  # Tune retries it (on --resume) from the checkpoint
            raise RuntimeError(f"trial {run_dir.name} " + (f"stopped before its end ({launcher.run.stop_reason})"
                                                           if not completed else "had no final evaluation"))
        status = launcher.run.status
        return {"name": run_dir.name, "episodes": status["counters"]["episodes"], "version": ckpt["version"],
                "final_test": slim_test(launcher.run.final_test), "train_s": time.time() - start,
                "episodes_per_s": (status["counters"]["episodes"] - first) / max(time.time() - start, 1e-9)}
    finally:
        launcher.shutdown()
        status_server.stop()


def slim_test(test: dict) -> dict:
    """A test result without its runs (every run's error stays in the trial's tests.jsonl)."""
    out = {k: v for k, v in test.items() if k not in ("final", "raw")}
    if "raw" in test:
        out["raw"] = slim_test(test["raw"])
    return out


def protocol(cfg: Config, n_stimuli: int, cross_stimuli: str) -> dict:
    """The paper's claims on the trial's final weights (the tested policy's: averaged with
    --ema-decay; n_stimuli 0: none), and the large test on another stimulus set
    (generalisation) if one is given; on the nominal head, as aec_dist.evaluate."""
    from aec_dist import evaluate
    from aec_dist.learner import checkpoint, evaluation
    from aec_dist.learner.agent import Agent
    from aec_dist.learner.networks import AECNet
    from aec_dist.sim.env import BinocularHeadEnv

    ckpt = checkpoint.load(cfg.run_dir)
    weights = ckpt.weights if ckpt.averaged is None else ckpt.averaged
    config = cfg.replace(tensorboard=False)
    out: dict = {"protocol_stimuli": n_stimuli}
    if n_stimuli:
        out["claims"] = evaluate.claims(evaluate.run_protocol(config, weights, n_stimuli))
    if cross_stimuli:
        other = "" if cross_stimuli == BUILTIN else cross_stimuli
        env = BinocularHeadEnv(config.replace(stimuli=other))
        net = AECNet()
        net.set_flat(weights)
        try:
            test = evaluation.test_error(env, Agent(net), n_stimuli=cfg.eval_large_stimuli, distance=cfg.eval_distance)
        finally:
            env.close()
        out["cross_test"] = {"stimuli": other or "built-in", **slim_test(test)}
    return out


def _progress_metrics(status: dict) -> dict:
    metrics = {"episodes": status["counters"]["episodes"], "version": status["version"],
               "episodes_per_s": status["throughput"]["episodes_per_s"], "finished": False}
    metrics.update({k: v for k, v in (status.get("tests") or {}).items() if k.startswith("errors/")})
    return metrics


def _final_metrics(result: dict) -> dict:
    metrics = {"episodes": result["episodes"], "version": result["version"], "finished": True,
               "episodes_per_s": result["episodes_per_s"]}
    metrics.update({f"errors/test_{j}": result["final_test"][j] for j in JOINTS if result.get("final_test")})
    metrics.update({f"cross/test_{j}": result["cross_test"][j] for j in JOINTS if result.get("cross_test")})
    return metrics


# --- the sweep (the driver) ---
def tuner(sweep_dir: Path, spec: dict, restore: bool):
    from ray import tune

    def resources(params: dict):
        return tune.PlacementGroupFactory([{}] + trial_cpus(Config.from_dict(params["configs"][params["trial"]])),
                                          strategy="PACK")

    trainable = tune.with_resources(run_trial, resources)
    base = Config.from_dict(spec["base"])
    # the trial's name is the one varied parameter (Tune's table shows it); its config is looked up
    space = {"trial": tune.grid_search([t["name"] for t in spec["trials"]]),
             "configs": {t["name"]: trial_config(base, t, sweep_dir).persistable() for t in spec["trials"]},
             "protocol_stimuli": spec["protocol_stimuli"], "cross_stimuli": spec["cross_stimuli"]}
    if restore:
        return tune.Tuner.restore(str(sweep_dir / "tune"), trainable, resume_unfinished=True, resume_errored=True,
                                  param_space=space)
    return tune.Tuner(trainable, param_space=space, run_config=tune.RunConfig(
        name="tune", storage_path=str(sweep_dir), verbose=1),
        tune_config=tune.TuneConfig(max_concurrent_trials=spec["max_concurrent"] or None,
                                    trial_name_creator=lambda t: t.config["trial"],
                                    trial_dirname_creator=lambda t: t.config["trial"]))


def summarise(sweep_dir: Path) -> dict:
    """Every trial's configuration, curves and results, and per group (all but the seed)
    their means and standard deviations: the summary.json of the sweep."""
    from aec_dist import evaluate

    spec = json.loads((sweep_dir / SWEEP_FILE).read_text())
    out_trials, groups = [], {}
    for t in spec["trials"]:
        run_dir = sweep_dir / "trials" / t["name"]
        result = json.loads((run_dir / TRIAL_FILE).read_text()) if (run_dir / TRIAL_FILE).is_file() else None
        curves = evaluate.training_curves([run_dir])
        run = next(iter(curves.values()))["runs"][0] if curves else None
        record = {"name": t["name"], "overrides": t["overrides"], "run_dir": str(run_dir), "finished": bool(result),
                  "config": evaluate._run_config(run_dir) or None,
                  "episodes": result["episodes"] if result else (run["test_episode"][-1] if run and run["test_episode"]
                                                                 else 0)}
        if run:
            record["test_curve"] = {"episode": run["test_episode"], **{j: run[f"test_{j}"] for j in JOINTS}}
            record["train_curve"] = {"episode": run["train_episode"], **{j: run[f"train_{j}"] for j in JOINTS}}
            record["episodes_to_stay_below_1"] = evaluate.episodes_to_subpixel(run)
        if result:
            record.update({k: result[k] for k in ("final_test", "claims", "cross_test", "train_s", "episodes_per_s",
                                                  "protocol_stimuli", "machine") if k in result})
        out_trials.append(record)
        groups.setdefault(group_key(t["overrides"]), []).append((record, run))
    return {"sweep_dir": str(sweep_dir), "grid": spec["grid"], "base": spec["base"], "trials": out_trials,
            "groups": {k: _pool(v) for k, v in groups.items()}}


def write_summary(sweep_dir: Path) -> dict:
    summary = summarise(sweep_dir)
    (sweep_dir / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    report(summary, sweep_dir / "report")
    return summary


def _mean_std(values: list[float]) -> dict:
    return {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)} if values else None


def _pool(trials: list[tuple[dict, dict | None]]) -> dict:
    """A group's means and standard deviations over its finished trials: (record, curves) pairs."""
    from aec_dist import evaluate

    records = [r for r, _ in trials]
    done = [r for r in records if r["finished"]]
    out: dict = {"seeds": [r["overrides"].get("seed") for r in records], "finished": len(done)}
    out["final_test"] = {j: _mean_std([r["final_test"][j] for r in done]) for j in JOINTS}
    out["cross_test"] = {j: _mean_std([r["cross_test"][j] for r in done if "cross_test" in r]) for j in JOINTS}
    out["subpixel_all_at_end"] = (sum(all(r["final_test"][j] < 1 for j in JOINTS) for r in done) / len(done)
                                  if done else None)
    out["episodes_to_stay_below_1"] = {}
    for j in (*JOINTS, "all"):
        reached = [r["episodes_to_stay_below_1"][j] for r in done if r["episodes_to_stay_below_1"][j] is not None]
        out["episodes_to_stay_below_1"][j] = {**(_mean_std(reached) or {"mean": None, "std": None, "n": 0}),
                                              "never": len(done) - len(reached)}
    claims = [r["claims"] for r in done if "claims" in r]
    out["claims"] = {j: {k: _mean_std([c[j][k] for c in claims]) for k in claims[0][j]} for j in JOINTS} if claims else {}
    runs = [run for r, run in trials if r["finished"] and run]
    if runs:
        pooled = evaluate.pool_runs(runs)
        for kind in ("test", "train"):
            out[f"{kind}_curve"] = {"episode": pooled[f"{kind}_episode"],
                                    **{j: {k: pooled[f"{kind}_{j}_{k}"] for k in ("mean", "std")} for j in JOINTS}}
    return out


def _pm(stat: dict | None, digits: int = 2) -> str:
    if not stat or stat.get("mean") is None:
        return "-"
    return f"{stat['mean']:.{digits}f} ± {stat['std']:.{digits}f}"


def tables(summary: dict) -> list[tuple[list[str], list[list[str]]]]:
    """The sweep's numbers as (header, rows) tables: results per group, and the claims per
    group and joint (left out when no trial has finished its protocol)."""
    results = [[key, f"{g['finished']}/{len(g['seeds'])}", " / ".join(_pm(g["final_test"][j]) for j in JOINTS),
                f"{_pm(below, 0)} (never: {below['never']})",
                "-" if g["subpixel_all_at_end"] is None else f"{g['subpixel_all_at_end']:.0%}",
                " / ".join(_pm(g["cross_test"][j]) for j in JOINTS)]
               for key, g in summary["groups"].items() for below in [g["episodes_to_stay_below_1"]["all"]]]
    claims = [[key, j, f"{_pm(c['v_shape_trained'])} ({_pm(c['v_shape_random'])})", _pm(c["diagonal"]),
               f"{_pm(c.get('from_4_within_1_after_1'))} / {_pm(c.get('from_4_within_1_after_2'))}",
               f"{_pm(c['within_1_after_1'])} / {_pm(c['within_1_after_2'])}"]
              for key, g in summary["groups"].items() for j, c in g["claims"].items()]
    out = [(["group", "seeds done", "final test error pan / tilt / vergence", "episodes until < 1 stays (all joints)",
             "sub-pixel at end", "cross-stimuli test error"], results)]
    if claims:
        out.append((["group", "joint", "V-shape: error 4 over 0, trained (random)", "diagonal policy",
                     "within 1 after 1 / 2 iterations, from ±4", "same, all starts −4…4"], claims))
    return out


def table(summary: dict) -> str:
    """The sweep's tables as Markdown (the README's Results take it as it is)."""
    line = lambda cells: "| " + " | ".join(cells) + " |"  # noqa: E731
    return "\n\n".join("\n".join([line(header), "|" + "---|" * len(header), *map(line, rows)])
                       for header, rows in tables(summary)) + "\n"


def report(summary: dict, out: Path) -> None:
    """The paper's training figure (mean and standard deviation over seeds per group, test
    error greedy and training error epsilon-greedy per joint) and the tables, as HTML."""
    import html

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), sharex=True)
    for key, g in summary["groups"].items():
        for row, kind in enumerate(("test", "train")):
            if f"{kind}_curve" not in g:
                continue
            x = np.array(g[f"{kind}_curve"]["episode"])
            for col, j in enumerate(JOINTS):
                mean, std = (np.array(g[f"{kind}_curve"][j][k]) for k in ("mean", "std"))
                (line,) = axes[row, col].plot(x, mean, label=f"{key} ({g['finished']} seeds)")
                axes[row, col].fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    for row, kind in enumerate(("test error (greedy)", "training error (epsilon-greedy)")):
        for col, j in enumerate(JOINTS):
            ax = axes[row, col]
            ax.axhline(1.0, color="grey", lw=0.8, ls=":")
            ax.set_yscale("log")
            ax.set_title(f"{j}: {kind}")
            ax.set_xlabel("episodes")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "training.png", dpi=90)
    plt.close(fig)
    row = lambda tag, cells: "<tr>" + "".join(f"<{tag}>{html.escape(c)}</{tag}>" for c in cells) + "</tr>"  # noqa: E731
    body = "".join("<table border=1>" + row("th", header) + "".join(row("td", r) for r in rows) + "</table>"
                   for header, rows in tables(summary))
    (out / "index.html").write_text(
        "<!doctype html><html><head><meta charset='utf-8'><title>aec_dist sweep</title></head><body>"
        f"<h1>Sweep {html.escape(summary['sweep_dir'])}</h1><figure><img src='training.png' width='100%'>"
        "<figcaption>Mean (line) and standard deviation (band) over seeds; dotted: 1 (sub-pixel).</figcaption>"
        f"</figure>{body}</body></html>\n")


def main(argv: list[str] | None = None) -> int:
    fields = [f.name for f in dataclasses.fields(Config) if f.name not in PER_TRIAL]
    parser = build_parser("python -m aec_dist.sweep", __doc__.strip().splitlines()[0], fields)
    sweep = parser.add_argument_group("sweep")
    sweep.add_argument("--sweep-dir", default="runs/sweep", help="the sweep's directory (default: runs/sweep)")
    sweep.add_argument("--seeds", default="1", help="seeds: 1-5, 1,3,7 or 1-3,8 (default: 1)")
    sweep.add_argument("--reward", nargs="+", choices=["new", "old"], default=["new"], dest="rewards",
                       help="rewards (default: new)")
    sweep.add_argument("--grid", action="append", default=[], metavar="FIELD=V1,V2",
                       help="another axis over any config field (repeatable)")
    sweep.add_argument("--cross-stimuli", default="", metavar="DIR",
                       help=f"also test each trial on this stimulus set (generalisation to unseen images; "
                       f"'{BUILTIN}': the photos bundled with scikit-image)")
    sweep.add_argument("--protocol-stimuli", type=int, default=20,
                       help="test stimuli of the after-training protocol (claims; default 20, the paper's; 0: none)")
    sweep.add_argument("--max-concurrent", type=int, default=0, help="trials at once (default: as the cluster holds)")
    sweep.add_argument("--resume", default="", metavar="SWEEP_DIR", dest="resume_sweep",
                       help="continue an interrupted sweep with its own settings (no other flag)")
    sweep.add_argument("--summary", default="", metavar="SWEEP_DIR",
                       help="only rewrite the summary and report of a sweep from its trials so far (no training)")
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
    except (SweepError, ConfigError, StimulusError, CheckpointError, launch.LaunchError, PrecisionError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    base = Config.from_dict(spec["base"])
    try:
        how, dashboard = launch.connect(base.address)
    except launch.LaunchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    import ray

    try:
        try:  # the trials' learner device, resolved here: their reservations hold the GPU
            base = launch.with_learner_device(base)
        except launch.LaunchError as e:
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
        # (a sweep stopped before Tune first saved its state starts its trials afresh)
        grid = tuner(sweep_dir, spec, restore=(sweep_dir / "tune").is_dir()).fit()
        summary = write_summary(sweep_dir)
    finally:
        ray.shutdown()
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
    if args.max_concurrent < 0 or args.protocol_stimuli < 0:
        raise SweepError("--max-concurrent and --protocol-stimuli must be >= 0")
    if args.cross_stimuli and args.cross_stimuli != BUILTIN:
        try:
            StimulusSet(args.cross_stimuli)
        except StimulusError as e:
            raise SweepError(f"--cross-stimuli: {e}") from None
    base = launch.absolute_paths(config_from_args(args, parser))
    grid, seeds = parse_grid(args.grid), parse_seeds(args.seeds)
    spec = {"base": base.persistable(), "grid": {"seed": seeds, "reward": args.rewards, **grid},
            "trials": trials(seeds, args.rewards, grid),
            "cross_stimuli": (str(Path(args.cross_stimuli).absolute()) if args.cross_stimuli not in ("", BUILTIN)
                              else args.cross_stimuli),
            "protocol_stimuli": args.protocol_stimuli, "max_concurrent": args.max_concurrent}
    for t in spec["trials"]:  # bad input fails now, not in a trial hours later
        launch.check_inputs(trial_config(base, t, sweep_dir))
    sweep_dir.mkdir(parents=True, exist_ok=True)
    (sweep_dir / SWEEP_FILE).write_text(json.dumps(spec, indent=1) + "\n")
    return sweep_dir, spec


if __name__ == "__main__":
    sys.exit(main())

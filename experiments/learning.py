"""Learning benchmark: train from scratch with the single-process trainer, record the
SPEC §9 test error over episodes, and when each joint gets (and stays) below 1.

    python -m experiments.learning --reward new --seed 1 --episodes 10000 --torch-threads 2
    python -m experiments.learning --compare experiments/results/learning/*.json [--out NAME.png]
    python -m experiments.learning --from-log runs/bench-single-old-s1   # a run stopped early

Writes experiments/results/learning/<tag>-<reward>-s<seed>.json (the curves, downsampled
training numbers, wall time, updates/s); the full per-episode log goes to
runs/bench-<tag>-<reward>-s<seed>/metrics.jsonl. --compare prints a table of several
runs (e.g. reward "new" against "old" on the same seeds) and draws their curves.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from aec_dist.config import Config
from aec_dist.flags import build_parser, config_from_args
from aec_dist.interfaces import CURVE_BLOCK
from aec_dist.learner.precision import resolve_precision
from aec_dist.learner.trainer import Trainer
from aec_dist.logs import JsonlLogger, read_jsonl
from aec_dist.report.curves import episodes_to_subpixel
from aec_dist.sim.head import JOINTS
from experiments.common import RESULTS, machine

OUT = RESULTS / "learning"


def summarise(log: Path) -> dict:
    records = list(read_jsonl(log))
    tests = [r for r in records if "errors/test_pan" in r]
    train = [r for r in records if "losses/ae_parvo" in r]
    curve = {"episode": [r["step"] for r in tests]}
    for j in JOINTS:
        curve[j] = [r[f"errors/test_{j}"] for r in tests]
    keys = [k for k in train[0] if k.startswith(("errors/", "losses/", "rewards/"))] if train else []
    blocks = [train[i:i + CURVE_BLOCK] for i in range(0, len(train), CURVE_BLOCK)]  # training numbers: block means
    train_curve = {"episode": [b[-1]["step"] for b in blocks]}
    for k in keys:
        train_curve[k] = [float(np.mean([r[k] for r in b])) for b in blocks]
    below = episodes_to_subpixel({"test_episode": curve["episode"], **{f"test_{j}": curve[j] for j in JOINTS}})
    return {"test_curve": curve, "train_curve": train_curve, "first_staying_below_1": {j: below[j] for j in JOINTS},
            "all_joints_first_staying_below_1": below["all"]}


def train(argv: list[str]) -> None:
    parser = build_parser("python -m experiments.learning", "train and record the test-error curve",
                          fields=["seed", "episodes", "reward", "precision", "torch_threads", "eval_every",
                                  "stimuli"])
    parser.add_argument("--tag", default="single", help="name prefix of the result files")
    args = parser.parse_args(argv)
    config = config_from_args(args, parser)
    name = f"{args.tag}-{config.reward}-s{config.seed}"
    run_dir = Path("runs") / f"bench-{name}"
    log_path = run_dir / "metrics.jsonl"
    log_path.unlink(missing_ok=True)
    config = config.replace(run_dir=str(run_dir), precision=resolve_precision(config.precision))  # "auto" recorded as what ran
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "run.json").write_text(json.dumps({"config": config.to_dict()}, indent=1) + "\n")  # for --from-log
    logger = JsonlLogger(log_path)
    trainer = Trainer(config, logger)
    start = time.perf_counter()
    try:
        trainer.run()
    finally:
        wall = time.perf_counter() - start
        logger.close()
        trainer.save(run_dir / "checkpoint.pt")
        trainer.close()
    summary = summarise(log_path)
    records = [r for r in read_jsonl(log_path) if "perf/update_s" in r]
    result = {"machine": machine(), "config": config.to_dict(), "episodes": trainer.episodes,
              "wall_s": wall, "episodes_per_s": trainer.episodes / wall,
              "update_s_mean": float(np.mean([r["perf/update_s"] for r in records])),
              "play_s_mean": float(np.mean([r["perf/episode_s"] for r in records])),
              "eval_s_total": float(sum(r.get("perf/eval_s", 0.0) for r in read_jsonl(log_path))),
              **summary}
    result["updates_per_s"] = trainer.version / wall
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    print_table([result])
    print("wrote", path)


def print_table(results: list[dict]) -> None:
    print(f"{'run':28s} {'episodes':>8s} {'wall':>8s} {'upd/s':>6s}  final test error (pan tilt vergence)"
          f"   first staying < 1 (pan tilt vergence all)")
    for r in results:
        c = r["test_curve"]
        b = r["first_staying_below_1"]
        name = f"{r['config']['reward']} seed {r['config']['seed']} {r['config']['precision']}"
        print(f"{name:28s} {r['episodes']:8d} {r['wall_s'] / 60:7.1f}m {r['updates_per_s']:6.2f}  "
              f"{c['pan'][-1]:5.2f} {c['tilt'][-1]:5.2f} {c['vergence'][-1]:5.2f}"
              f"{'':14s}{b['pan']!s:>6s} {b['tilt']!s:>6s} {b['vergence']!s:>6s} {r['all_joints_first_staying_below_1']!s:>6s}")


def compare(paths: list[str], out_name: str = "comparison.png") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = [json.loads(Path(p).read_text()) for p in paths]
    print_table(results)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), sharey=True)
    for r in results:
        c, label = r["test_curve"], f"{r['config']['reward']} s{r['config']['seed']} {r['config']['precision']}"
        if "run_dir" in r:  # a distributed run: name it by its run directory
            label = f"{Path(r['run_dir']).name}: {label}"
        for ax, j in zip(axes, JOINTS):
            ax.plot(c["episode"], c[j], label=label)
    for ax, j in zip(axes, JOINTS):
        ax.axhline(1.0, color="k", lw=0.8, ls="--")
        ax.set_title(f"{j} test error")
        ax.set_xlabel("episode")
        ax.set_ylabel("px/iteration" if j != "vergence" else "px")
        ax.set_yscale("log")
    axes[0].legend()
    fig.tight_layout()
    out = OUT / out_name
    fig.savefig(out, dpi=90)
    print("wrote", out)


def from_log(run_dir: Path, tag: str) -> None:
    """The result file of a run stopped before its budget, from its log (wall time and
    rates from the log's own timestamps; the config from the run's run.json, or for a run
    made before run.json was written, from its directory name, precision unknown)."""
    log = run_dir / "metrics.jsonl"
    records = list(read_jsonl(log))
    train_records = [r for r in records if "perf/update_s" in r]
    name = run_dir.name[len("bench-"):] if run_dir.name.startswith("bench-") else run_dir.name
    _, reward, seed = name.rsplit("-", 2)
    if (run_dir / "run.json").is_file():
        config = json.loads((run_dir / "run.json").read_text())["config"]
    else:
        config = {**Config(reward=reward, seed=int(seed[1:]), torch_threads=2).to_dict(), "precision": "unknown"}
    wall = records[-1]["time"] - records[0]["time"]
    result = {"machine": machine(), "config": config, "episodes": len(train_records), "wall_s": wall,
              "episodes_per_s": len(train_records) / wall, "stopped_early": True,
              "update_s_mean": float(np.mean([r["perf/update_s"] for r in train_records])),
              "play_s_mean": float(np.mean([r["perf/episode_s"] for r in train_records])),
              "eval_s_total": float(sum(r.get("perf/eval_s", 0.0) for r in records)),
              "updates_per_s": len(train_records) / wall, **summarise(log)}
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{tag}-{reward}-{seed}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    print_table([result])
    print("wrote", path)


def main() -> None:
    argv = sys.argv[1:]
    if argv and argv[0] == "--compare":
        paths = argv[1:]
        out = "comparison.png"
        if "--out" in paths:
            i = paths.index("--out")
            out, paths = paths[i + 1], paths[:i] + paths[i + 2:]
        compare(paths, out)
    elif argv and argv[0] == "--from-log":
        from_log(Path(argv[1]), argv[2] if len(argv) > 2 else "single")
    else:
        train(argv)


if __name__ == "__main__":
    main()

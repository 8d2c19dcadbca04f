"""Self-calibration under perturbation: break a trained head, measure recovery.

    python -m experiments.recalibration --checkpoints RUN_A RUN_B [--episodes-after 1500]
                                       [--eval-every 250] [--only NAME ...]
                                       [--lr-schedule constant|cosine|linear] [--out DIR]

For each trained checkpoint (a 10 000-episode run directory) and each perturbation of
PERTURBATIONS:
- before: the SPEC §9 test error of the checkpoint's weights on the nominal head;
- frozen: the same weights on the perturbed head (learning frozen at the change: what
  the policy's own robustness gives);
- learning: `python -m aec_dist.launch --resume RUN --perturb "E:..."` (E = the
  checkpoint's episode count: the change comes at once), the test error every
  --eval-every episodes for --episodes-after episodes;
- recovery: episodes after the change until every joint's test error stays below 1
  (None: it never does within the run), and the final test error.

--lr-schedule: the resumed runs' schedule (default: the launch's); a decaying one continues
from the checkpoint's updates, so past --lr-decay-episodes it learns at --lr-final x the rate.

Writes {NAME}-s{SEED}.json per run, summary.json and recovery.png (test error per joint
against episodes since the change: learning, with the frozen and the before levels as
lines) into --out (default experiments/results/recalibration/).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from aec_dist.config import Config
from aec_dist.report.curves import recovery
from aec_dist.sim.head import JOINTS
from experiments.common import RESULTS, machine

OUT = RESULTS / "recalibration"
PERTURBATIONS = {
    "none": "",  # the control: resumed the same way, nothing changed (a resume starts with empty replay buffers)
    "vergence_gain_1.5": "vergence_gain=1.5",
    "vergence_gain_0.67": "vergence_gain=0.67",
    "pan_gain_1.5": "pan_gain=1.5",
    "right_blur_1": "right_blur=1",
    "vertical_2px": "right_vertical_px=2",
}


def static_test_error(run_dir: Path, perturbation: str) -> dict[str, float]:
    """The checkpoint's weights, not learning, on the head perturbed by `perturbation`."""
    from aec_dist.learner import checkpoint
    from aec_dist.learner.agent import Agent
    from aec_dist.learner.evaluation import test_error
    from aec_dist.learner.networks import make_network
    from aec_dist.sim.env import BinocularHeadEnv
    from aec_dist.sim.perturb import Schedule

    ckpt = checkpoint.load(run_dir)
    net = make_network(ckpt.config.network)
    net.set_flat(ckpt.weights)
    env = BinocularHeadEnv(Config(seed=ckpt.config.seed))
    env.set_perturbation(Schedule(f"0:{perturbation}").at(0) if perturbation else Schedule().at(0))
    try:
        r = test_error(env, Agent(net), n_stimuli=Config().eval_stimuli, distance=Config().eval_distance)
    finally:
        env.close()
    return {j: r[j] for j in JOINTS}


def recover(run_dir: Path, name: str, perturbation: str, after: int, eval_every: int, out_dir: Path,
            lr_schedule: str | None = None) -> dict:
    from aec_dist.learner import checkpoint

    ckpt = checkpoint.load(run_dir)
    start, seed = ckpt.counters["episodes"], ckpt.config.seed
    target = out_dir / f"run-{name}-s{seed}"
    if target.exists():
        import shutil

        shutil.rmtree(target)
    t0 = time.time()
    cmd = [sys.executable, "-m", "aec_dist.launch", "--address", "local", "--resume", str(run_dir),
           "--run-dir", str(target), "--seed", str(seed), "--episodes", str(start + after),
           "--eval-every", str(eval_every), "--no-tensorboard", "--log-every", "60", "--grpc-address", "127.0.0.1:0",
           "--ema-decay", "0"]  # the raw weights' recovery, as frozen() tests them (averaged ones lag ~1 000 updates)
    if perturbation:
        cmd += ["--perturb", f"{start}:{perturbation}"]
    if lr_schedule:
        cmd += ["--lr-schedule", lr_schedule]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3 * 3600)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    records = [json.loads(line) for line in (target / "metrics.jsonl").open()]
    tests = [r for r in records if "errors/test_pan" in r and r["step"] >= start]
    curve = [{"since_change": r["step"] - start, **{j: r[f"errors/test_{j}"] for j in JOINTS},
              "perturbation": r.get("eval/perturbation", -1)} for r in tests]
    marks = [r for r in records if "perturbation/index" in r]
    around = recovery(tests, start, perturbation, None)  # as the evaluation report measures it
    return {"wall_s": time.time() - t0, "start_episode": start, "seed": seed, "curve": curve,
            "changes_logged": [(r["step"], r["perturbation/text"]) for r in marks],
            "episodes_to_stay_below_1": around["episodes_to_stay_below_1"], "final": around["last"]}


def figure(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["name"] for r in results))
    fig, axes = plt.subplots(len(names), 3, figsize=(12, 2.6 * len(names)), squeeze=False, sharex=True)
    for row, name in enumerate(names):
        for r in (r for r in results if r["name"] == name):
            for col, j in enumerate(JOINTS):
                ax = axes[row][col]
                x = [0] + [p["since_change"] for p in r["learning"]["curve"]]
                y = [r["frozen"][j]] + [p[j] for p in r["learning"]["curve"]]
                line, = ax.plot(x, y, marker=".", label=f"learning, seed {r['seed']}")
                ax.axhline(r["frozen"][j], color=line.get_color(), ls="--", lw=0.8)
                ax.axhline(r["before"][j], color=line.get_color(), ls=":", lw=0.8)
                ax.axhline(1.0, color="grey", lw=0.5)
                ax.set_title(f"{PERTURBATIONS[name] or 'none (control)'}: {j}", fontsize=9)
                ax.set_yscale("log")
        axes[row][0].set_ylabel("test error")
    for ax in axes[-1]:
        ax.set_xlabel("episodes since the change")
    axes[0][0].legend(fontsize=7, title="-- frozen, : before", title_fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", required=True, help="trained run directories (or checkpoints)")
    parser.add_argument("--episodes-after", type=int, default=1500)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--only", nargs="*", default=None, choices=sorted(PERTURBATIONS))
    parser.add_argument("--merge", action="store_true",
                        help="keep the results of earlier runs in --out for the figure and "
                             "summary (with --only)")
    parser.add_argument("--runs-dir", default="/tmp/aec_recalibration", help="where the runs' directories go")
    parser.add_argument("--lr-schedule", choices=["constant", "cosine", "linear"], default=None,
                        help="the resumed runs' learning-rate schedule (default: the launch's default)")
    parser.add_argument("--out", type=Path, default=OUT, help="where the results go")
    args = parser.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    runs = Path(args.runs_dir)
    runs.mkdir(parents=True, exist_ok=True)
    results = []
    for ckpt in map(Path, args.checkpoints):
        before = static_test_error(ckpt, "")
        for name in args.only or PERTURBATIONS:
            perturbation = PERTURBATIONS[name]
            frozen = static_test_error(ckpt, perturbation)
            learning = recover(ckpt, name, perturbation, args.episodes_after, args.eval_every, runs, args.lr_schedule)
            r = {"name": name, "perturbation": perturbation, "checkpoint": str(ckpt), "seed": learning["seed"],
                 "lr_schedule": args.lr_schedule or Config().lr_schedule,
                 "before": before, "frozen": frozen, "learning": learning}
            results.append(r)
            (out / f"{name}-s{learning['seed']}.json").write_text(json.dumps({"machine": machine(), **r}, indent=1))
            fmt = lambda d: " ".join(f"{j} {d[j]:.2f}" for j in JOINTS)  # noqa: E731
            print(f"{name:20} seed {learning['seed']}: before {fmt(before)} | frozen {fmt(frozen)} | after "
                  f"{args.episodes_after}: {fmt(learning['final'])} | stays below 1 after "
                  f"{learning['episodes_to_stay_below_1']} episodes ({learning['wall_s'] / 60:.1f} min)", flush=True)
    if args.merge:  # the runs of the other perturbations, from earlier invocations
        done = {(r["name"], r["seed"]) for r in results}
        for path in sorted(out.glob("*-s*.json")):
            r = json.loads(path.read_text())
            if (r.get("name"), r.get("seed")) not in done and r.get("name") in PERTURBATIONS:
                results.append(r)
        order = list(PERTURBATIONS)
        results.sort(key=lambda r: (order.index(r["name"]), r["seed"]))
    figure(results, out / "recovery.png")
    summary = {name: {"perturbation": PERTURBATIONS[name],
                      "episodes_to_stay_below_1": [r["learning"]["episodes_to_stay_below_1"]
                                                   for r in results if r["name"] == name],
                      "before": {j: float(np.mean([r["before"][j] for r in results if r["name"] == name]))
                                 for j in JOINTS},
                      "frozen": {j: float(np.mean([r["frozen"][j] for r in results if r["name"] == name]))
                                 for j in JOINTS},
                      "final": {j: float(np.mean([r["learning"]["final"][j] for r in results if r["name"] == name]))
                                for j in JOINTS}}
               for name in dict.fromkeys(r["name"] for r in results)}
    (out / "summary.json").write_text(json.dumps({"machine": machine(), "episodes_after": args.episodes_after,
                                                  "eval_every": args.eval_every, "perturbations": summary},
                                                 indent=1) + "\n")
    print("wrote", out / "summary.json", out / "recovery.png")


if __name__ == "__main__":
    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    main()

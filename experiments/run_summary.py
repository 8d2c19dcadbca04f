"""Summarise a distributed run (a launch's run directory) like experiments.learning does a
single-process one, and compare the two.

    python -m experiments.run_summary RUN_DIR [--baseline experiments/results/learning/single-new-s1.json]

Writes experiments/results/learning/dist-<name>.json: the test-error curve, when each
joint first gets and stays below 1 (episodes and wall time), updates/s, staleness mean
and max, where a worker cycle's time went in the run (medians of the workers' own
`perf/...` records, which include waiting for a core), the evaluations' share of the
wall time (while one ran) and of the compute (their CPU seconds), and the speed-up over
the single-process trainer for the same episodes.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import numpy as np

from aec_dist.config import Config
from aec_dist.interfaces import DropReason
from aec_dist.logs import read_jsonl
from aec_dist.sim.head import JOINTS
from benchmarks.common import machine
from experiments.learning import OUT, summarise

CYCLE_PARTS = {"simulator": "perf/sim_s", "acting": "perf/act_s", "gradient": "perf/gradient_s",
               "weight fetch": "perf/fetch_s", "reply wait": "perf/reply_wait_s",
               "cycle, CPU time": "perf/cycle_cpu_s"}
"""The workers' per-episode records (aec_dist/actors/worker.py): wall times, but cycle_cpu_s is the
worker process's CPU time for the whole cycle (fetch, episode, gradient, the push's serialisation)."""


def where_time_went(applied: list[dict], tests: list[dict], wall_s: float, large: list[dict] | None = None) -> dict:
    """The medians of the workers' cycle records (ms) and, for the periodic tests and the
    large ones (each on an evaluator of its own), their count, mean seconds and the share
    of the run's wall time during which one was running (the final tests, after training,
    are not in the run's wall time)."""
    cycle = {name: 1e3 * float(np.median([r[key] for r in applied if key in r]))
             for name, key in CYCLE_PARTS.items() if any(key in r for r in applied)}
    out: dict = {"cycle_ms_median": cycle}
    for name, records in (("evaluations", tests), ("large_tests", large or [])):
        evals = [t["perf/eval_s"] for t in records if "perf/eval_s" in t]
        out[name] = {"count": len(evals), "mean_s": float(np.mean(evals)) if evals else None,
                     "running_share_of_wall": sum(evals) / wall_s}
    return out


def compute_share(applied: list[dict], tests: list[dict]) -> dict | None:
    """What the tests cost: their evaluators' CPU seconds (every test of the run, the final
    ones included) over those plus the workers' (the parameter server's are left out, so
    this overstates the share a little). On a machine the run keeps busy this is the share
    of the wall time the tests take; the running share above overstates it, since a test
    runs beside training on shared cores. None for logs from before perf/eval_cpu_s."""
    cpu = [t["perf/eval_cpu_s"] for t in tests if t.get("perf/eval_cpu_s")]
    if not cpu:
        return None
    workers = sum(r.get("perf/cycle_cpu_s", 0.0) for r in applied)
    large = [t["perf/eval_cpu_s"] for t in tests if t.get("perf/eval_cpu_s") and t.get("eval/large")]
    return {"tests": len(cpu), "eval_cpu_s": float(sum(cpu)), "large_cpu_s": float(sum(large)),
            "workers_cpu_s": float(workers), "share": float(sum(cpu) / (sum(cpu) + workers)),
            "per_episode_worker_cpu_s": workers / max(1, len(applied))}


def schedule_share(periodic_cpu_s: float, worker_cpu_s_per_episode: float, config: Config) -> float:
    """The tests' share of a run's compute at config's schedule, from one periodic test's CPU
    seconds (one weight set) and the workers' CPU seconds per episode: the periodic tests
    before config.episodes, the large ones every eval_large_every before it and the final
    one (eval_large_stimuli / eval_stimuli periodic tests' worth each; the final periodic
    value is read off it), for one weight set or two with --eval-raw."""
    n = config.episodes
    periodic = len(range(config.eval_every, n, config.eval_every)) if config.eval_every else 0
    large = (len(range(config.eval_large_every, n, config.eval_large_every)) if config.eval_large_every else 0) + 1
    weight_sets = 2 if config.ema_decay and config.eval_raw else 1
    tests = (periodic + large * config.eval_large_stimuli / config.eval_stimuli) * periodic_cpu_s * weight_sets
    return tests / (tests + n * worker_cpu_s_per_episode)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--baseline", type=Path, default=OUT / "single-new-s1.json")
    args = parser.parse_args()
    log = args.run_dir / "metrics.jsonl"
    records = list(read_jsonl(log))
    applied = [r for r in records if r.get("applied")]
    end = applied[-1]["time"]
    tests = [r for r in records if "errors/test_pan" in r]
    # the tests that ran while it trained (the final ones come after: not in its wall time)
    in_run = [r for r in tests if r["time"] <= end + 1]
    large = [r for r in records if "errors/large_test_pan" in r and r["time"] <= end + 1]
    run = json.loads((args.run_dir / "run.json").read_text())
    start = run["started"]
    summary = summarise(log)
    # wall time at which each test's weights existed: the time of the episode they were labelled with
    time_of_episode = {r["step"]: r["time"] for r in applied}
    wall = {t["step"]: time_of_episode.get(t["step"], t["time"]) - start for t in tests}
    below = summary["all_joints_first_staying_below_1"]
    staleness = np.array([r["perf/staleness"] for r in applied])
    result = {
        "machine": machine(), "config": run["config"], "run_dir": str(args.run_dir),
        "episodes": len(applied), "wall_s": end - start, "episodes_per_s": len(applied) / (end - start),
        "updates_per_s": len(applied) / (end - start),
        "staleness": {"mean": float(staleness.mean()), "max": int(staleness.max()),
                      "histogram": {int(k): int(v) for k, v in zip(*np.unique(staleness, return_counts=True))}},
        "dropped": {r.value: sum(1 for x in records if x.get("reason") == r) for r in DropReason},
        **where_time_went(applied, in_run, end - start, large),
        "compute": compute_share(applied, [r for r in records if "perf/eval_s" in r]),
        "all_joints_below_1_at_wall_s": wall.get(below) if below is not None else None,
        "first_staying_below_1_wall_s": {j: (wall.get(e) if e is not None else None)
                                         for j, e in summary["first_staying_below_1"].items()},
        **summary,
    }
    periodic_cpu = [t["perf/eval_cpu_s"] for t in tests if t.get("perf/eval_cpu_s")]  # (the final one costs 0)
    if result["compute"] and periodic_cpu:
        config = Config.from_dict(run["config"])
        sets = 2 if config.ema_decay and config.eval_raw else 1  # per weight set, per the default's stimuli
        result["compute"]["periodic_cpu_s"] = (float(np.median(periodic_cpu)) / sets
                                               * Config().eval_stimuli / config.eval_stimuli)
        result["compute"]["default_schedule_share"] = schedule_share(
            result["compute"]["periodic_cpu_s"], result["compute"]["per_episode_worker_cpu_s"], Config())
    if args.baseline.is_file():
        base = json.loads(args.baseline.read_text())
        base_log = Path("runs") / f"bench-{args.baseline.stem}" / "metrics.jsonl"
        n = min(result["episodes"], base["episodes"])
        result["baseline"] = {"file": os.path.relpath(args.baseline), "episodes": base["episodes"], "wall_s": base["wall_s"]}
        result["speedup_same_episodes"] = (base["wall_s"] * n / base["episodes"]) / (result["wall_s"] * n / result["episodes"])
        base_below = base["all_joints_first_staying_below_1"]
        result["baseline"]["all_joints_first_staying_below_1"] = base_below
        if base_log.is_file() and base_below is not None:
            base_records = list(read_jsonl(base_log))
            t0 = base_records[0]["time"]
            result["baseline"]["all_joints_below_1_at_wall_s"] = next(
                r["time"] - t0 for r in base_records if r.get("step") == base_below and "errors/test_pan" in r)
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"dist-{args.run_dir.name}.json"
    path.write_text(json.dumps(result, indent=1) + "\n")
    c, b = result["test_curve"], result["first_staying_below_1"]
    print(f"{result['episodes']} episodes in {result['wall_s'] / 60:.1f} min = {result['episodes_per_s']:.2f} episodes/s "
          f"(= updates/s); staleness mean {result['staleness']['mean']:.2f} max {result['staleness']['max']}")
    evals = result["evaluations"]
    print("worker cycle in the run (median ms, wall): "
          + ", ".join(f"{k} {v:.0f}" for k, v in result["cycle_ms_median"].items())
          + f"; {evals['count']} periodic tests, running {evals['running_share_of_wall']:.0%} of the wall time; "
          f"{result['large_tests']['count']} large tests, {result['large_tests']['running_share_of_wall']:.0%}")
    if result["compute"]:
        cpu = result["compute"]
        print(f"tests' share of the run's compute (CPU s, workers + evaluators): {cpu['share']:.1%} "
              f"({cpu['tests']} tests {cpu['eval_cpu_s']:.0f} s, of which large {cpu['large_cpu_s']:.0f} s; "
              f"workers {cpu['workers_cpu_s']:.0f} s)")
        if cpu.get("default_schedule_share") is not None:
            print(f"at the default schedule, from this run's periodic tests ({cpu['periodic_cpu_s']:.0f} CPU s each, "
                  f"per weight set and {Config().eval_stimuli} stimuli) and its workers' CPU per episode: "
                  f"{cpu['default_schedule_share']:.1%} of a default {Config().episodes}-episode run's compute")
    print("final test error: " + "  ".join(f"{j} {c[j][-1]:.2f}" for j in JOINTS))
    print("first staying below 1 (episode): " + "  ".join(f"{j} {b[j]}" for j in JOINTS) + f"  all {below}"
          + (f" at {result['all_joints_below_1_at_wall_s'] / 60:.1f} min" if below is not None else ""))
    if "speedup_same_episodes" in result:
        print(f"speed-up over the single-process trainer for the same episodes: {result['speedup_same_episodes']:.2f}x")
    print("wrote", path)


if __name__ == "__main__":
    main()

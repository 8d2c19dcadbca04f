"""The steadiness arms: each arm a sweep of seeds, compared on one table and figure.

    python -m experiments.steady ARM_SWEEP_DIR [ARM_SWEEP_DIR ...] [--out experiments/results/steady]
                                [--window 3000 5000] [--keep]

An arm is a `python -m aec_dist.sweep` directory (3 seeds x 5 000 episodes of one setting,
the periodic test every 500, with --ema-decay --eval-raw its raw weights tested beside the
averaged ones); its code commit is read from ARM/commit.txt. Per trial, from its metrics.jsonl and
tests.jsonl:
- the periodic test at the last tested episode and the mean of the last 3 tests, per
  joint, on the paper's 16-start statistic and the 4-start one, for the tested (averaged)
  and the raw weights; the 90 % bootstrap interval of the last-3 mean over stimuli;
- the sd of consecutive-test differences over the --window of episodes, per joint, and
  what they are made of (per_stimulus_changes: the sd they would have if each stimulus's
  change were independent, the share of the 3 largest changes);
- magno bursts: runs of 50-episode blocks whose magno autoencoder loss is above 2x the
  median of the 20 blocks before (and their largest ratio); what the 200 episodes before
  each burst looked like against the run (the diagnosis: largest slips, joint-limit hits,
  crops, critic gradient norms);
- the final large test (mean, interval, its own sd) and episodes/s; for a trial trained on
  other stimuli, its sweep's large test on the built-in set beside (--cross-stimuli builtin).
Writes OUT/<arm>-s<seed>.json per trial (with the commit and the CPU model), OUT/summary.json,
OUT/table.md and OUT/curves.png. --keep: the arms whose trial JSONs OUT already holds (their
sweep directories may be gone) stay in the summary, table and figure, ahead of the new ones.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from aec_dist.learner.evaluation import bootstrap_interval
from aec_dist.logs import read_jsonl
from aec_dist.report.sweep import TRIAL_FILE
from aec_dist.sim.head import JOINTS
from experiments.common import RESULTS
from experiments.noise_floor import test_to_test_sd

OUT = RESULTS / "steady"
BLOCK = 50
BURST_RATIO = 2.0
BASELINE_BLOCKS = 20
BEFORE = 200
"""Episodes before a burst whose numbers the diagnosis compares with the REFERENCE episodes."""
REFERENCE = 1000
"""Episodes before those: what the run was like just before (its own stage of learning)."""
STOPPED_GAP_S = 300.0
"""Seconds between two episodes that mean the run was stopped (the periodic test runs beside
training, so training never pauses this long while it runs)."""
DIAGNOSIS_KEYS = ("episode/max_slip", "episode/limit_hits", "episode/max_vergence_error", "grads/critic_pan_norm",
                  "grads/critic_tilt_norm", "grads/ae_magno_norm", "losses/critic_pan", "losses/critic_tilt",
                  "errors/train_pan", "errors/train_tilt", "perf/staleness")


def blocks(applied: list[dict], key: str) -> tuple[np.ndarray, np.ndarray]:
    """(last episode, mean of key) per block of BLOCK applied episodes."""
    n = len(applied) // BLOCK
    values = np.array([np.mean([r[key] for r in applied[i * BLOCK:(i + 1) * BLOCK] if key in r]) for i in range(n)])
    ends = np.array([applied[(i + 1) * BLOCK - 1]["step"] for i in range(n)])
    return ends, values


def bursts(applied: list[dict], key: str = "losses/ae_magno", ratio: float = BURST_RATIO) -> list[dict]:
    """Runs of blocks whose mean is above `ratio` x the median of the BASELINE_BLOCKS before."""
    ends, values = blocks(applied, key)
    out: list[dict] = []
    for i in range(BASELINE_BLOCKS, len(values)):
        r = values[i] / np.median(values[i - BASELINE_BLOCKS:i])
        if r > ratio:
            if out and out[-1]["last_block"] == i - 1:
                out[-1].update(last_block=i, end=int(ends[i]), max_ratio=max(out[-1]["max_ratio"], float(r)))
            else:
                out.append({"first_block": i, "last_block": i, "start": int(ends[i] - BLOCK + 1), "end": int(ends[i]),
                            "max_ratio": float(r)})
    return out


def largest_ratio(applied: list[dict], key: str = "losses/ae_magno") -> float:
    ends, values = blocks(applied, key)
    ratios = [values[i] / np.median(values[i - BASELINE_BLOCKS:i]) for i in range(BASELINE_BLOCKS, len(values))]
    return float(max(ratios)) if ratios else float("nan")


def series(applied: list[dict], key: str) -> dict[int, float]:
    """One logged number by episode."""
    return {r["step"]: r[key] for r in applied if key in r}


def window_mean(value: dict[int, float], lo: int, hi: int) -> float | None:
    """The mean over episodes lo .. hi-1 (None where none logged it)."""
    v = [value[k] for k in range(lo, hi) if k in value]
    return float(np.mean(v)) if v else None


def diagnose(applied: list[dict], burst: dict) -> dict:
    """The BEFORE episodes before a burst and the burst against the REFERENCE episodes before
    those: the mean of each DIAGNOSIS_KEYS number, its ratio to the reference's, and the crops
    seen most. (A local reference: against the whole run, whose early episodes have large
    errors, any late stretch looks calm.)"""
    start, end = burst["start"], burst["end"]
    out: dict = {}
    for key in DIAGNOSIS_KEYS:
        value = series(applied, key)
        base = window_mean(value, start - BEFORE - REFERENCE, start - BEFORE)
        if base is None:
            continue
        for name, lo, hi in (("before", start - BEFORE, start), ("during", start, end + 1)):
            mean = window_mean(value, lo, hi)
            if mean is not None:
                out.setdefault(key, {})[name] = mean
                out[key][f"{name}_ratio"] = mean / base if base else None
        out.setdefault(key, {})["reference"] = base
    crops: dict[str, int] = {}
    for r in applied:
        if start - BEFORE <= r["step"] <= end and "episode/crop" in r:
            name = str(r["episode/crop"]).split("@")[0]
            crops[name] = crops.get(name, 0) + 1
    out["crops_before_and_during"] = dict(sorted(crops.items(), key=lambda kv: -kv[1]))
    return out


def rises(applied: list[dict], key: str = "grads/ae_magno_norm", above: float = 1.2, step: int = 100) -> list[list]:
    """[start, ratio] of each BEFORE-episode window (every `step` episodes) whose mean of `key`
    is above `above` x that of the REFERENCE episodes before it: how often the diagnosis's
    lead-up numbers rise without a burst."""
    value = series(applied, key)
    out = []
    for start in range(REFERENCE + 1, max(value, default=0) - BEFORE + 2, step):
        window, ref = window_mean(value, start, start + BEFORE), window_mean(value, start - REFERENCE, start)
        if window is not None and ref and window > above * ref:
            out.append([start, window / ref])
    return out


def trial_summary(run_dir: Path, window: tuple[int, int]) -> dict:
    records = list(read_jsonl(run_dir / "metrics.jsonl"))
    applied = [r for r in records if r.get("applied")]
    periodic = [r for r in records if "errors/test_pan" in r]
    large = [r for r in records if "errors/large_test_pan" in r]
    test_runs = list(read_jsonl(run_dir / "tests.jsonl")) if (run_dir / "tests.jsonl").is_file() else []
    runs = {r["step"]: r for r in test_runs if not r.get("large")}
    config = json.loads((run_dir / "run.json").read_text())["config"]
    out: dict = {"run_dir": str(run_dir), "seed": config["seed"], "config": config, "episodes": len(applied),
                 "episodes_per_s": episodes_per_s(applied),
                 "curve": {"episode": [r["step"] for r in periodic]}}
    kinds = [("tested", "errors/test_", "final")] + ([("raw", "errors/test_raw_", "raw_final")]
                                                     if periodic and "errors/test_raw_pan" in periodic[-1] else [])
    for kind, prefix, final_key in kinds:
        k = {"curve": {j: [r[f"{prefix}{j}"] for r in periodic] for j in JOINTS},
             "curve_4start": {j: [r[f"{prefix}{j}_4start"] for r in periodic] for j in JOINTS},
             "last": {j: periodic[-1][f"{prefix}{j}"] for j in JOINTS},
             "last_4start": {j: periodic[-1][f"{prefix}{j}_4start"] for j in JOINTS},
             "last3": {j: float(np.mean([r[f"{prefix}{j}"] for r in periodic[-3:]])) for j in JOINTS},
             "last3_4start": {j: float(np.mean([r[f"{prefix}{j}_4start"] for r in periodic[-3:]])) for j in JOINTS}}
        sd = test_to_test_sd(records, window, prefix)
        k["test_to_test_sd"] = {j: sd[j] for j in JOINTS}
        in_window = [runs[r["step"]] for r in periodic if window[0] <= r["step"] <= window[1] and r["step"] in runs
                     and final_key in runs[r["step"]]]
        if len(in_window) >= 3:
            k["changes"] = per_stimulus_changes(in_window, final_key)
        last3 = [runs[r["step"]] for r in periodic[-3:] if r["step"] in runs and final_key in runs[r["step"]]]
        if last3:  # each stimulus's mean over starts and the last 3 tests
            k["last3_per_stimulus"] = {j: np.mean([per_stimulus(t, final_key, j) for t in last3],
                                                  axis=0).tolist() for j in JOINTS}
        if large:
            lp = "errors/large_test_" + ("raw_" if kind == "raw" else "")
            k["large"] = {j: {s: large[-1][f"{lp}{j}{suffix}"] for s, suffix in
                              (("mean", ""), ("mean_4start", "_4start"), ("ci_lo", "_ci_lo"), ("ci_hi", "_ci_hi"))}
                          for j in JOINTS}
            k["large"]["stimuli"] = large[-1].get("eval/stimuli")
            k["large"]["episode"] = large[-1]["step"]
        out[kind] = k
    if runs and large:
        last_large = [r for r in test_runs if r.get("large")][-1]  # its own sd: bootstrap over its stimuli
        out["large_test_sd_of_mean"] = {j: bootstrap_interval(per_stimulus(last_large, "final", j))[2]
                                        for j in JOINTS}
    result = json.loads((run_dir / TRIAL_FILE).read_text()) if (run_dir / TRIAL_FILE).is_file() else {}
    out["machine"] = result.get("machine")
    cross = result.get("cross_test")  # a sweep trial trained on one stimulus set, tested on another
    if cross:
        out["cross_test"] = {"stimuli": cross["stimuli"],
                             **{j: {s: cross["stats"][j][s] for s in ("mean", "mean_4start", "ci_lo", "ci_hi",
                                                                      "sd_of_mean", "n_stimuli")}
                                for j in JOINTS}}
    found = bursts(applied)
    out["bursts"] = [{**b, "diagnosis": diagnose(applied, b)} for b in found]
    out["magno_grad_rises"] = rises(applied)
    out["magno_largest_block_ratio"] = largest_ratio(applied)
    out["parvo_largest_block_ratio"] = largest_ratio(applied, "losses/ae_parvo")
    ends, magno = blocks(applied, "losses/ae_magno")
    out["magno_blocks"] = {"episode": ends.tolist(), "loss": magno.tolist()}
    return out


def episodes_per_s(applied: list[dict], gap_s: float = STOPPED_GAP_S) -> float:
    """Applied episodes per second of the time the run trained: a gap of gap_s or more between
    consecutive episodes is a stop (an interrupted trial continued later) and is left out."""
    dt = np.diff([r["time"] for r in applied])
    running = dt[dt < gap_s]
    return float(len(running) / running.sum()) if running.size and running.sum() > 0 else 0.0


def per_stimulus_changes(tests: list[dict], key: str = "final") -> dict:
    """What consecutive periodic tests' differences are made of. The test is deterministic on
    fixed stimuli, so a difference is the weights moving; per joint: `independent_sd`, the
    sd a difference of the stimulus mean would have if each stimulus's change (its error,
    mean over starts) were independent with no shift common to all (rms over the pairs of
    sd(changes) / sqrt(n)): a test of k stimuli would show sqrt(n / k) of it; and
    `top3_share`, the mean share of a difference's absolute per-stimulus changes carried
    by its 3 largest."""
    out = {}
    for j in JOINTS:
        per = [per_stimulus(t, key, j) for t in tests]
        changes = [b - a for a, b in zip(per, per[1:])]
        out[j] = {"independent_sd": float(np.sqrt(np.mean([c.var(ddof=1) / len(c) for c in changes]))),
                  "top3_share": float(np.mean([np.sort(np.abs(c))[-3:].sum() / max(np.abs(c).sum(), 1e-12)
                                               for c in changes]))}
    return out


def per_stimulus(test: dict, key: str, joint: str) -> np.ndarray:
    """A tests.jsonl record's error per stimulus: the mean over starts of |error|
    (key "final" for the tested weights, "raw_final" for the raw ones)."""
    return np.abs(np.array(test[key][joint])).mean(axis=0)


def arm_summary(name: str, trials: list[dict]) -> dict:
    out: dict = {"arm": name, "seeds": [t["seed"] for t in trials], "episodes": [t["episodes"] for t in trials],
                 "episodes_per_s": float(np.mean([t["episodes_per_s"] for t in trials])),
                 "bursts_per_run": [len(t["bursts"]) for t in trials],
                 "magno_largest_block_ratio": [t["magno_largest_block_ratio"] for t in trials]}
    for kind in ("tested", "raw"):
        if not all(kind in t for t in trials):
            continue
        k: dict = {}
        for stat in ("last", "last_4start", "last3", "last3_4start"):
            k[stat] = {j: float(np.mean([t[kind][stat][j] for t in trials])) for j in JOINTS}
        k["test_to_test_sd_per_seed"] = {j: [t[kind]["test_to_test_sd"][j] for t in trials] for j in JOINTS}
        if all("changes" in t[kind] for t in trials):
            k["independent_sd_per_seed"] = {j: [t[kind]["changes"][j]["independent_sd"] for t in trials]
                                            for j in JOINTS}
        if all("last3_per_stimulus" in t[kind] for t in trials):
            k["last3_interval"] = {}
            for j in JOINTS:
                per_stimulus = np.mean([t[kind]["last3_per_stimulus"][j] for t in trials], axis=0)
                lo, hi, _ = bootstrap_interval(per_stimulus)
                k["last3_interval"][j] = [lo, hi]
        if all("large" in t[kind] for t in trials):
            k["large_mean"] = {j: float(np.mean([t[kind]["large"][j]["mean"] for t in trials])) for j in JOINTS}
        k["curve"] = pooled_curve(trials, kind)
        out[kind] = k
    if all("cross_test" in t for t in trials):
        out["cross_test"] = {"stimuli": trials[0]["cross_test"]["stimuli"],
                             "mean": {j: float(np.mean([t["cross_test"][j]["mean"] for t in trials])) for j in JOINTS}}
    if all("large_test_sd_of_mean" in t for t in trials):
        out["large_test_sd_of_mean"] = {j: [t["large_test_sd_of_mean"][j] for t in trials] for j in JOINTS}
    return out


def pooled_curve(trials: list[dict], kind: str) -> dict:
    """Mean and sd over seeds of the periodic test at the points every trial tested. A test
    starts when it falls due (at the next episode or so: 501, 3 001) and one can be missing
    (lost with a stopped trial), so tests are matched by the --eval-every point they
    belong to, not by their index."""
    every = trials[0]["config"]["eval_every"]
    points = [{round(e / every) * every: i for i, e in enumerate(t["curve"]["episode"])} for t in trials]
    common = sorted(set.intersection(*(set(p) for p in points)))
    return {"episode": common,
            **{j: {stat: [float(f([t[kind]["curve"][j][p[e]] for t, p in zip(trials, points)])) for e in common]
                   for stat, f in (("mean", np.mean), ("std", np.std))} for j in JOINTS}}


def table(arms: list[dict]) -> str:
    f = lambda d: " / ".join(f"{d[j]:.2f}" for j in JOINTS)  # noqa: E731
    sd = lambda d: " / ".join(max((v for v in d[j] if v is not None), default=float("nan")).__format__(".2f")  # noqa: E731
                              for j in JOINTS)
    rows = ["| arm | weights | test at the end, 16 starts (4 starts) | mean of the last 3 tests [90 % interval] | "
            "largest per-seed test-to-test sd | large test at the end | bursts per run (largest ratio) | episodes/s |",
            "|---|---|---|---|---|---|---|---|"]
    for a in arms:
        for kind in ("tested", "raw"):
            if kind not in a:
                continue
            k = a[kind]
            interval = (" " + " / ".join(f"[{k['last3_interval'][j][0]:.2f}, {k['last3_interval'][j][1]:.2f}]"
                                         for j in JOINTS)) if "last3_interval" in k else ""
            cross = (f" ({f(a['cross_test']['mean'])})" if "cross_test" in a and kind == "tested" else "")
            rows.append(f"| {a['arm']} | {kind} | {f(k['last'])} ({f(k['last_4start'])}) | {f(k['last3'])}{interval} | "
                        f"{sd(k['test_to_test_sd_per_seed'])} | {f(k['large_mean']) if 'large_mean' in k else '-'}{cross} | "
                        f"{', '.join(map(str, a['bursts_per_run']))} ({max(a['magno_largest_block_ratio']):.1f}) | "
                        f"{a['episodes_per_s']:.2f} |")
    return "\n".join(rows) + ("\n\nPan / tilt / vergence; mean over the arm's seeds. An arm trained on other "
                               "stimuli (--stimuli) shows its large test on those, and in brackets the same test "
                               "on the built-in set (the sweep's --cross-stimuli builtin).\n")


def figure(arms: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.5), sharey=True, layout="constrained")
    for a in arms:
        for kind, style in (("tested", "-"), ("raw", ":")):
            if kind not in a:
                continue
            c = a[kind]["curve"]
            x = np.array(c["episode"])
            for ax, j in zip(axes, JOINTS):
                mean, std = np.array(c[j]["mean"]), np.array(c[j]["std"])
                (line,) = ax.plot(x, mean, style, label=f"{a['arm']} ({kind})")
                if kind == "tested":
                    ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.12)
    for ax, j in zip(axes, JOINTS):
        ax.axhline(1.0, color="grey", lw=0.8, ls="--")
        ax.axhline(0.7, color="grey", lw=0.6, ls=":")
        ax.set_yscale("log")
        ax.set_title(f"{j}: periodic test (16 starts x 20 stimuli)")
        ax.set_xlabel("episodes")
    axes[0].set_ylabel("test error, mean over seeds (band: sd)")
    axes[0].legend(fontsize=7)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def arm_record(name: str, trials: list[dict]) -> dict:
    """arm_summary with the commit and the CPU model its trials (trial_summary's, with those) ran on."""
    first = trials[0]
    return {**arm_summary(name, trials), "commit": first.get("commit", "unknown"),
            "cpu": first["machine"]["cpu"] if first.get("machine") else "unknown"}


def kept_arms(out: Path, replaced: set[str]) -> list[dict]:
    """The arms of the trial JSONs already in `out` (<arm>-s<seed>.json), but those in `replaced`."""
    trials: dict[str, list[dict]] = {}
    for path in sorted(out.glob("*-s*.json")):
        arm = path.stem.rsplit("-s", 1)[0]
        if arm not in replaced:
            trials.setdefault(arm, []).append(json.loads(path.read_text()))
    return [arm_record(arm, ts) for arm, ts in trials.items()]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("arms", type=Path, nargs="+")
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--window", type=int, nargs=2, default=(3000, 5000))
    parser.add_argument("--keep", action="store_true", help="keep the arms whose trial JSONs are in --out already")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    arms = kept_arms(args.out, {arm.name for arm in args.arms}) if args.keep else []
    for arm in args.arms:
        commit = (arm / "commit.txt").read_text().strip() if (arm / "commit.txt").is_file() else "unknown"
        trials = []
        for run_dir in sorted((arm / "trials").iterdir()):
            if not (run_dir / TRIAL_FILE).is_file():
                print(f"{run_dir.name}: not finished, left out")
                continue
            t = trial_summary(run_dir, tuple(args.window))
            if any(seen["seed"] == t["seed"] for seen in trials):  # one file per seed: never overwrite a trial
                raise SystemExit(f"{arm}: {run_dir.name} records seed {t['seed']}, as another trial of the arm does "
                                 "(a run resumed without its --seed records the default, 1)")
            t["commit"] = commit
            (args.out / f"{arm.name}-s{t['seed']}.json").write_text(json.dumps(t, indent=1) + "\n")
            trials.append(t)
        if trials:
            arms.append(arm_record(arm.name, trials))
    (args.out / "summary.json").write_text(json.dumps(arms, indent=1) + "\n")
    text = table(arms)
    (args.out / "table.md").write_text(text)
    figure(arms, args.out / "curves.png")
    print(text)
    print("wrote", args.out)


if __name__ == "__main__":
    main()

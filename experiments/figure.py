"""The paper's figure over seeds, reward new against old, at 10 000 episodes: one result file
per finished trial of a sweep, then the figures, the claims and the targets from all of them.

    python -m aec_dist.sweep --sweep-dir /work/sweeps/figure --seeds 1-5 --reward new old \
        --episodes 10000 --max-concurrent 1 --cross-stimuli MCGILL_DIR --address local
    python -m experiments.figure /work/sweeps/figure [--out experiments/results/figure]

Per finished trial, OUT/<reward>-s<seed>.json: its config, machine and commit, the training
error (epsilon-greedy, means over 50-episode blocks) and every periodic test (with its 90 %
interval), the final large test, the cross tests, the claims (report/protocol.claims, on the
protocol's 20 stimuli and the final large test) and the protocol's sets as the figures draw
them. From every OUT/*-s*.json: OUT/summary.json (per reward, mean and sd over seeds; the
claims with their 90 % intervals over seeds, Student's t; each target met or not; the untrained
heads of experiments.random_heads as reward "random"), OUT/table.md (rewards and targets),
OUT/claims.md (each claim and every test, new against old, with intervals) and the
figures OUT/training.png (per reward and joint, training and test error against episodes,
mean +- sd over seeds), OUT/behaviour.png (mean |error| per iteration from each start,
pooled over seeds; per seed in behaviour-seeds.png) and OUT/vshape.png (reconstruction
error against the error, trained against random weights). A trial's file is written once:
a later run of this command keeps it (trials finish in different sessions).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from aec_dist.report.curves import training_curves
from aec_dist.report.sweep import TRIAL_FILE
from aec_dist.run.record import read_run_json
from aec_dist.sim.head import JOINTS
from experiments.common import RESULTS

OUT = RESULTS / "figure"
T90 = {1: 6.314, 2: 2.920, 3: 2.353, 4: 2.132, 5: 2.015, 6: 1.943, 7: 1.895, 8: 1.860, 9: 1.833}
"""Student's t quantile (0.95) by degrees of freedom: a two-sided 90 % interval of a mean over
n seeds is mean +- T90[n - 1] sd / sqrt(n) (the normal's 1.645 beyond; 5 seeds: 2.132)."""


def trial_record(run_dir: Path) -> dict:
    result = json.loads((run_dir / TRIAL_FILE).read_text())
    run = read_run_json(run_dir)
    config = run.get("config", {})
    curves = next(iter(training_curves([run_dir]).values()))["runs"][0]
    return {"reward": config["reward"], "seed": config["seed"], "config": config, "machine": result.get("machine"),
            "commit": run.get("commit", "unknown"), "continuations": run.get("continuations", []),
            "episodes": result["episodes"], "train_s": result.get("train_s"),
            "episodes_per_s": result.get("episodes_per_s"), "curves": curves, "final_test": result["final_test"],
            "cross_tests": result.get("cross_tests", []), "claims": result.get("claims"), "sets": result.get("sets")}


def is_trial_file(path: Path) -> bool:
    """A trained trial's file (<reward>-s<seed>.json), not a random head's (experiments.random_heads)."""
    return path.name.split("-s")[0] in ("new", "old")


def interval(values: list[float]) -> dict:
    v = np.asarray(values, float)
    half = T90.get(len(v) - 1, 1.645) * v.std(ddof=1) / math.sqrt(len(v)) if len(v) > 1 else float("nan")
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0, "lo": float(v.mean() - half),
            "hi": float(v.mean() + half), "n": len(v)}


def by_reward(trials: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for t in sorted(trials, key=lambda t: (t["reward"], t["seed"])):
        out.setdefault(t["reward"], []).append(t)
    return out


def common_tests(trials: list[dict]) -> list[int]:
    """The --eval-every points every trial tested (a test starts at the episode it falls due, or just after)."""
    every = trials[0]["config"]["eval_every"]
    return sorted(set.intersection(*({round(e / every) * every for e in t["curves"]["test_episode"]} for t in trials)))


def test_at(t: dict, joint: str, point: int) -> float:
    every = t["config"]["eval_every"]
    for e, v in zip(t["curves"]["test_episode"], t["curves"][f"test_{joint}"]):
        if round(e / every) * every == point:
            return v
    raise KeyError(point)


def summarise(trials: list[dict]) -> dict:
    out: dict = {}
    for reward, ts in by_reward(trials).items():
        points = common_tests(ts)
        r: dict = {"seeds": [t["seed"] for t in ts], "test_points": points,
                   "test": {j: [interval([test_at(t, j, p) for t in ts]) for p in points] for j in JOINTS},
                   "final_large": {j: interval([t["final_test"][j] for t in ts]) for j in JOINTS},
                   "final_large_per_seed": {j: [t["final_test"][j] for t in ts] for j in JOINTS}}
        if all(t["claims"] for t in ts):
            keys = [k for k in ts[0]["claims"][JOINTS[0]] if isinstance(ts[0]["claims"][JOINTS[0]][k], float)]
            r["claims"] = {j: {k: interval([t["claims"][j][k] for t in ts]) for k in keys} for j in JOINTS}
            r["v_ratio_per_seed"] = {j: [t["claims"][j]["v_shape_trained"] / t["claims"][j]["v_shape_random"]
                                         for t in ts] for j in JOINTS}
        r.update(cross_tests(ts))
        out[reward] = r
    out["targets"] = targets(out, by_reward(trials))
    return out


def summarise_random(heads: list[dict]) -> dict:
    """The untrained heads' (experiments.random_heads) large and cross tests, mean and sd over seeds."""
    heads = sorted(heads, key=lambda h: h["seed"])
    return {"seeds": [h["seed"] for h in heads],
            "final_large": {j: interval([h["final_test"][j] for h in heads]) for j in JOINTS},
            "final_large_per_seed": {j: [h["final_test"][j] for h in heads] for j in JOINTS},
            "n_stimuli": heads[0]["final_test"]["n_stimuli"], **cross_tests(heads)}


def cross_tests(records: list[dict]) -> dict:
    """Each cross-test set's errors per joint over the records (seeds), and its stimuli count."""
    cross: dict = {}
    n: dict = {}
    for rec in records:
        for c in rec["cross_tests"]:
            for j in JOINTS:
                cross.setdefault(c["stimuli"], {k: [] for k in JOINTS})[j].append(c[j])
            n[c["stimuli"]] = c["n_stimuli"]
    return {"cross": cross, "cross_n_stimuli": n} if cross else {}


def targets(summary: dict, groups: dict[str, list[dict]]) -> list[dict]:
    """The figure issue's targets for reward new (and old against it), each met or not, with its numbers."""
    rows: list[dict] = []
    new = summary.get("new")
    if not new:
        return rows
    ts = groups["new"]
    worst = {j: max(new["final_large_per_seed"][j]) for j in JOINTS}
    rows.append({"target": "every seed below 1 on every joint at the end (large test)",
                 "met": all(v < 1 for v in worst.values()), "numbers": {"worst seed": worst}})
    means = {j: new["final_large"][j]["mean"] for j in JOINTS}
    rows.append({"target": "the seeds' mean <= 0.5 on every joint at the end", "met": all(v <= 0.5 for v in means.values()),
                 "numbers": {"mean": means}})
    late = [(p, {j: new["test"][j][k]["mean"] for j in JOINTS}) for k, p in enumerate(new["test_points"]) if p >= 4000]
    rows.append({"target": "the seeds' mean below 1 at every test from 4 000 on",
                 "met": bool(late) and all(v < 1 for _, m in late for v in m.values()),
                 "numbers": {"largest": {j: max(m[j] for _, m in late) for j in JOINTS} if late else None}})
    rises = {}
    for t in ts:
        c = t["curves"]
        pairs = [(e, {j: c[f"test_{j}"][k] for j in JOINTS}) for k, e in enumerate(c["test_episode"]) if e > 5000]
        rises[t["seed"]] = {j: max([b[1][j] - a[1][j] for a, b in zip(pairs, pairs[1:])], default=0.0) for j in JOINTS}
    rows.append({"target": "no test-to-test rise above 0.2 after 5 000 in any seed",
                 "met": all(v <= 0.2 for r in rises.values() for v in r.values()), "numbers": {"largest rise": rises}})
    old = summary.get("old")
    if old:
        points = [p for p in new["test_points"] if p in old["test_points"]]
        above = {p: {j: old["test"][j][old["test_points"].index(p)]["mean"] > new["test"][j][new["test_points"].index(p)]["mean"]
                     for j in JOINTS} for p in points}
        apart = {p: {j: old["test"][j][old["test_points"].index(p)]["lo"] > new["test"][j][new["test_points"].index(p)]["hi"]
                     for j in JOINTS} for p in points if p >= 2000}
        rows.append({"target": "reward old's mean above new's at every test", "met": all(v for a in above.values()
                                                                                          for v in a.values()),
                     "numbers": {"tests where not": [p for p, a in above.items() if not all(a.values())]}})
        rows.append({"target": "the 90 % intervals apart from 2 000 on",
                     "met": bool(apart) and all(v for a in apart.values() for v in a.values()),
                     "numbers": {"overlapping (episode: joints)": {p: [j for j in JOINTS if not a[j]]
                                                                  for p, a in apart.items() if not all(a.values())}}})
    if "claims" in new:
        c = new["claims"]
        after2 = {j: c[j]["test_mean_abs_after_2"]["mean"] if "test_mean_abs_after_2" in c[j]
                  else c[j]["mean_abs_after_2"]["mean"] for j in JOINTS}
        rows.append({"target": "mean |error| after two iterations from all starts <= 1 on every joint",
                     "met": all(v <= 1 for v in after2.values()), "numbers": {"mean": after2}})
        after1 = c["vergence"].get("test_mean_abs_after_1", c["vergence"]["mean_abs_after_1"])["mean"]
        rows.append({"target": "after one iteration <= 1 for vergence", "met": after1 <= 1,
                     "numbers": {"vergence": after1}})
        v = new["v_ratio_per_seed"]
        rows.append({"target": "the V-ratio against random weights >= 1.3 on every joint in every seed",
                     "met": all(x >= 1.3 for j in JOINTS for x in v[j]), "numbers": {"smallest": {j: min(v[j])
                                                                                                  for j in JOINTS}}})
    return rows


def table(summary: dict) -> str:
    f = lambda d: " / ".join(f"{d[j]['mean']:.2f} ± {d[j]['sd']:.2f}" for j in JOINTS)  # noqa: E731
    rewards = [r for r in ("new", "old", "random") if r in summary]
    sets = list(summary[rewards[0]].get("cross", {})) if rewards else []
    n = summary[rewards[0]].get("cross_n_stimuli", {}) if rewards else {}
    names = [f"{Path(s).name} ({n.get(s, '?')} stimuli)" for s in sets]
    rows = [["reward", "seeds", "large test at the end (random: episode 0)", *names], ["---"] * (3 + len(sets))]
    for reward in rewards:
        r = summary[reward]
        cross = [f({j: interval(r["cross"][s][j]) for j in JOINTS}) if s in r.get("cross", {}) else "" for s in sets]
        rows.append([reward, ", ".join(map(str, r["seeds"])), f(r["final_large"]), *cross])
    rows = ["| " + " | ".join(cells) + " |" for cells in rows]
    rows.append("")
    rows.append("Pan / tilt / vergence, mean ± sd over seeds" + (
        f" (random: each seed's initial weights, on {summary['random']['n_stimuli']} stimuli)." if "random" in summary
        else "."))
    rows += ["", "| target (reward new) | met | numbers |", "|---|---|---|"]
    for t in summary["targets"]:
        target = t["target"].replace("|", "\\|")
        rows.append(f"| {target} | {'yes' if t['met'] else 'no'} | `{json.dumps(t['numbers'], default=_round)}` |")
    return "\n".join(rows) + "\n"


def claims_table(summary: dict) -> str:
    """The paper's claims per reward and joint, each a mean over seeds with its 90 % interval,
    and the test error at every test (new against old): what docs/results.md quotes."""
    ci = lambda d: f"{d['mean']:.2f} [{d['lo']:.2f}, {d['hi']:.2f}]"  # noqa: E731
    rewards = [r for r in ("new", "old") if r in summary]
    rows = ["| claim: mean over seeds [90 % interval] | reward | " + " | ".join(JOINTS) + " |", "|---|---|---|---|---|"]
    claims = [("large test at the end", lambda r, j: ci(r["final_large"][j])),
              ("worst seed at the end", lambda r, j: f"{max(r['final_large_per_seed'][j]):.2f}"),
              ("V-ratio at \\|e\\| = 4, trained / random weights", lambda r, j: ci(interval(r["v_ratio_per_seed"][j]))),
              ("mean \\|error\\| after 1 iteration, 16 starts x test stimuli",
               lambda r, j: ci(r["claims"][j]["test_mean_abs_after_1"])),
              ("mean \\|error\\| after 2 iterations", lambda r, j: ci(r["claims"][j]["test_mean_abs_after_2"])),
              ("from +-4, share within 1 after 2 iterations",
               lambda r, j: ci(r["claims"][j]["test_from_4_within_1_after_2"]))]
    for name, cell in claims:
        for reward in rewards:
            if "claims" in summary[reward]:
                rows.append(f"| {name} | {reward} | " + " | ".join(cell(summary[reward], j) for j in JOINTS) + " |")
    if "random" in summary:
        rows.append("| large test, episode 0 | random | " + " | ".join(ci(summary["random"]["final_large"][j])
                                                                       for j in JOINTS) + " |")
    rows += ["", "| test at episode | " + " | ".join(f"{reward} {j}" for j in JOINTS for reward in rewards) + " |",
             "|---|" + "---|" * (len(JOINTS) * len(rewards))]
    points = [p for p in summary[rewards[0]]["test_points"] if all(p in summary[r]["test_points"] for r in rewards)]
    for p in points:
        cells = [ci(summary[r]["test"][j][summary[r]["test_points"].index(p)]) for j in JOINTS for r in rewards]
        rows.append(f"| {p} | " + " | ".join(cells) + " |")
    return "\n".join(rows) + "\n"


def _round(x):
    return round(float(x), 3)


def trailing_mean(values: list[float], k: int = 10) -> np.ndarray:
    """Each point the mean of itself and the k - 1 before it (fewer at the start)."""
    c = np.cumsum(np.concatenate([[0.0], values]))
    i = np.arange(1, len(values) + 1)
    return (c[i] - c[np.maximum(0, i - k)]) / np.minimum(i, k)


def figures(summary: dict, trials: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = by_reward(trials)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), sharex=True, layout="constrained")
    for reward, ts in groups.items():
        for col, j in enumerate(JOINTS):
            # training error: 50-episode block means, a trailing mean over 10 blocks (500 episodes), mean +- sd
            n = min(len(t["curves"]["train_episode"]) for t in ts)
            x = np.array(ts[0]["curves"]["train_episode"][:n])
            y = np.array([trailing_mean(t["curves"][f"train_{j}"][:n]) for t in ts])
            (line,) = axes[0, col].plot(x, y.mean(0), label=f"{reward} ({len(ts)} seeds)")
            axes[0, col].fill_between(x, y.mean(0) - y.std(0), y.mean(0) + y.std(0), color=line.get_color(), alpha=0.15)
            s = summary[reward]
            px = np.array(s["test_points"])
            m = np.array([v["mean"] for v in s["test"][j]])
            sd = np.array([v["sd"] for v in s["test"][j]])
            axes[1, col].plot(px, m, "o-", color=line.get_color(), label=reward)
            axes[1, col].fill_between(px, m - sd, m + sd, color=line.get_color(), alpha=0.15)
    if "random" in summary:  # each seed's initial weights: the test at episode 0 of either reward
        for col, j in enumerate(JOINTS):
            r = summary["random"]["final_large"][j]
            axes[1, col].errorbar([0], [r["mean"]], [[min(r["sd"], 0.9 * r["mean"])], [r["sd"]]], fmt="s",
                                  color="grey", label="episode 0 (random weights)")
    for col, j in enumerate(JOINTS):
        for row, what in enumerate(("training error (epsilon-greedy, episode end)", "test error (16 starts x 20 stimuli)")):
            ax = axes[row, col]
            ax.axhline(1.0, color="grey", lw=0.8, ls="--")
            ax.set_yscale("log")
            ax.set_title(f"{j}: {what}", fontsize=9)
        axes[1, col].set_xlabel("episodes")
    axes[0, 0].legend(fontsize=8)
    axes[1, 0].legend(fontsize=8)
    axes[0, 0].set_ylabel("mean ± sd over seeds")
    fig.savefig(out / "training.png", dpi=90)
    plt.close(fig)
    if not all(t["sets"] for t in trials):
        return
    for name, which in (("behaviour.png", None), ("behaviour-seeds.png", "seeds")):
        fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), sharey=True, layout="constrained")
        for reward, ts in groups.items():
            for col, j in enumerate(JOINTS):
                starts = ts[0]["sets"]["behaviour"]["starts"]
                means = np.array([t["sets"]["behaviour"][j]["mean"] for t in ts])  # (seeds, starts, iterations + 1)
                if which:
                    for t, m in zip(ts, means):
                        axes[col].plot(m[[k for k, s in enumerate(starts) if s != 0]].mean(0), lw=0.8,
                                       label=f"{reward} s{t['seed']}")
                else:
                    pooled = means[:, [k for k, s in enumerate(starts) if s != 0]].mean(1)  # over starts
                    (line,) = axes[col].plot(pooled.mean(0), "o-", ms=3, label=reward)
                    axes[col].fill_between(range(pooled.shape[1]), pooled.mean(0) - pooled.std(0),
                                           pooled.mean(0) + pooled.std(0), color=line.get_color(), alpha=0.15)
                axes[col].set_title(f"{j}: mean |error| from every start in [-4, 4]", fontsize=9)
                axes[col].set_xlabel("iteration")
        axes[0].set_ylabel("mean |error| (sd over seeds)" if not which else "mean |error| per seed")
        axes[0].legend(fontsize=7)
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2), layout="constrained")
    for reward, ts in groups.items():
        errors = ts[0]["sets"]["controlled"]["errors"]
        for col, j in enumerate(JOINTS):
            for kind, style in (("trained", "-"), ("random", ":")):
                y = np.array([t["sets"]["controlled"][j][kind] for t in ts])
                y = y / y[:, [errors.index(0.0)]]  # each seed relative to its error-0 value
                axes[col].plot(errors, y.mean(0), style, label=f"{reward}, {kind} weights")
            axes[col].set_title(f"{j}: reconstruction error / its value at 0", fontsize=9)
            axes[col].set_xlabel(f"{j} error")
    axes[0].legend(fontsize=7)
    fig.savefig(out / "vshape.png", dpi=90)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("sweeps", type=Path, nargs="*")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for sweep in args.sweeps:
        for run_dir in sorted((sweep / "trials").iterdir()):
            if not (run_dir / TRIAL_FILE).is_file():
                print(f"{run_dir.name}: not finished")
                continue
            t = trial_record(run_dir)
            path = args.out / f"{t['reward']}-s{t['seed']}.json"
            if path.is_file():
                continue  # written when it finished
            path.write_text(json.dumps(t, indent=1, default=_round) + "\n")
            print("wrote", path)
    trials = [json.loads(p.read_text()) for p in sorted(args.out.glob("*-s*.json")) if is_trial_file(p)]
    if not trials:
        return
    summary = summarise(trials)
    heads = [json.loads(p.read_text()) for p in sorted(args.out.glob("random-s*.json"))]
    if heads:
        summary["random"] = summarise_random(heads)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    text = table(summary)
    (args.out / "table.md").write_text(text)
    (args.out / "claims.md").write_text(claims_table(summary))
    figures(summary, trials, args.out)
    print(text)


if __name__ == "__main__":
    main()

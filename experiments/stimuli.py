"""Which stimuli to train on: each arm (a `python -m aec_dist.sweep` of 3 seeds x 5 000 episodes
on today's defaults but --stimuli) tested at the end on the built-in photos' large test and on
the 80 McGill images the project does not ship (the sweep's --cross-stimuli), against the
default (the 5 built-in photos; its recorded arm and McGill tests).

    python -m experiments.stimuli ARM_SWEEP_DIR [...] [--out experiments/results/stimuli]

Per trial: experiments.steady's trial summary (curves, steadiness, its own final large test)
with every cross test; writes OUT/<arm>-s<seed>.json, OUT/summary.json and OUT/table.md, the
default's arm from experiments/results/steady (default-epyc-s*.json and cross/*-on-mcgill.json,
the same commit's learning code, the same CPU model). The choice rule (the stimuli issue): the
arm best on McGill whose built-in large test is no worse than the default's by more than its
90 % interval.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from aec_dist.report.sweep import TRIAL_FILE
from aec_dist.sim.head import JOINTS
from experiments.common import RESULTS
from experiments.steady import trial_summary

OUT = RESULTS / "stimuli"
DEFAULT = RESULTS / "steady"
BUILTIN, MCGILL = "built-in", "mcgill"
SEEDS = 3  # per arm, as the default's recorded arm


def test_of(stats: dict) -> dict:
    """A test's per-joint mean and 90 % interval."""
    return {j: {k: stats[j][k] for k in ("mean", "ci_lo", "ci_hi")} for j in JOINTS}


def which(stimuli: str) -> str:
    return MCGILL if "mcgill" in stimuli.lower() else BUILTIN if stimuli in ("built-in", "builtin", "") else stimuli


def trial_record(run_dir: Path) -> dict:
    t = trial_summary(run_dir, (3000, 5000))
    result = json.loads((run_dir / TRIAL_FILE).read_text())
    t["own"] = {"stimuli": t["config"]["stimuli"] or BUILTIN, **{j: t["tested"]["large"][j] for j in JOINTS}}
    t["tests"] = {which(c["stimuli"]): test_of(c["stats"]) for c in result.get("cross_tests", [])}
    if which(t["config"]["stimuli"]) == BUILTIN:  # the default's own large test is the built-in one
        t["tests"][BUILTIN] = {j: t["tested"]["large"][j] for j in JOINTS}
    return t


def default_trials() -> list[dict]:
    """The default's 3 EPYC seeds: their own large test (built-in) and their McGill test."""
    out = []
    for seed in (1, 2, 3):
        t = json.loads((DEFAULT / f"default-epyc-s{seed}.json").read_text())
        mcgill = json.loads((DEFAULT / "cross" / f"default-epyc-s{seed}-on-mcgill.json").read_text())
        t["own"] = {"stimuli": BUILTIN, **{j: t["tested"]["large"][j] for j in JOINTS}}
        t["tests"] = {BUILTIN: {j: t["tested"]["large"][j] for j in JOINTS}, MCGILL: test_of(mcgill["stats"])}
        out.append(t)
    return out


def arm_summary(name: str, trials: list[dict]) -> dict:
    def mean(where: str) -> dict:
        return {j: float(np.mean([t[where][j]["mean"] if where == "own" else t["tests"][where][j]["mean"]
                                  for t in trials])) for j in JOINTS}

    out = {"arm": name, "stimuli": trials[0]["own"]["stimuli"], "seeds": [t["seed"] for t in trials],
           "commit": " ".join(sorted({t.get("commit", "unknown") for t in trials})),
           "cpu": trials[0]["machine"]["cpu"] if trials[0].get("machine") else "unknown", "own": mean("own")}
    for where in (BUILTIN, MCGILL):
        if all(where in t["tests"] for t in trials):
            out[where] = mean(where)
            out[f"{where}_per_seed"] = {j: [t["tests"][where][j]["mean"] for t in trials] for j in JOINTS}
            # the interval of the seeds' mean: half-widths of the seeds' own intervals, averaged
            out[f"{where}_halfwidth"] = {j: float(np.mean([(t["tests"][where][j]["ci_hi"] - t["tests"][where][j]["ci_lo"])
                                                            / 2 for t in trials])) for j in JOINTS}
    if MCGILL in out:
        out["mcgill_over_own"] = {j: out[MCGILL][j] / out["own"][j] for j in JOINTS}
    return out


def choose(arms: list[dict]) -> dict:
    """The arm best on McGill (mean over joints) among those whose built-in large test is within
    the default's 90 % half-width of it on every joint."""
    default = next(a for a in arms if a["arm"] == "default")
    ok = [a for a in arms if all(a[BUILTIN][j] <= default[BUILTIN][j] + default[f"{BUILTIN}_halfwidth"][j]
                                 for j in JOINTS)]
    best = min(ok, key=lambda a: float(np.mean([a[MCGILL][j] for j in JOINTS])))
    return {"chosen": best["arm"], "stimuli": best["stimuli"], "eligible": [a["arm"] for a in ok]}


def table(arms: list[dict]) -> str:
    f = lambda d: " / ".join(f"{d[j]:.2f}" for j in JOINTS)  # noqa: E731
    rows = ["| arm (--stimuli) | seeds | large test on its own stimuli | built-in photos (100 x 16) | McGill, 80 "
            "images never seen (100 x 16) | McGill over own | commit, CPU |", "|---|---|---|---|---|---|---|"]
    for a in arms:
        rows.append(f"| {a['arm']} (`{a['stimuli']}`) | {len(a['seeds'])} | {f(a['own'])} | {f(a[BUILTIN])} "
                    f"(±{f(a[f'{BUILTIN}_halfwidth'])}) | {f(a[MCGILL])} | "
                    + " / ".join(f"{a['mcgill_over_own'][j]:.2f}" for j in JOINTS)
                    + f" | {a['commit']}, {a['cpu'].split(' (')[0]} |")
    return ("\n".join(rows) + "\n\nPan / tilt / vergence: the large test's mean over the seeds (averaged weights), "
            "in brackets the seeds' mean 90 % half-width; McGill over own: the McGill test over the arm's own "
            "large test (in-distribution).\n")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("arms", type=Path, nargs="*")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    arms = [arm_summary("default", default_trials())]
    for arm in args.arms:
        commit = (arm / "commit.txt").read_text().strip() if (arm / "commit.txt").is_file() else "unknown"
        # the arm's trials recorded before (their run directories may be gone: a sweep
        # continued in another session, on another machine), then those finished here
        by_seed = {t["seed"]: t for t in (json.loads(p.read_text()) for p in sorted(args.out.glob(f"{arm.name}-s*.json")))}
        for run_dir in sorted((arm / "trials").iterdir()) if (arm / "trials").is_dir() else []:
            if not (run_dir / TRIAL_FILE).is_file():
                print(f"{arm.name}/{run_dir.name}: not finished, left out")
                continue
            t = {**trial_record(run_dir), "commit": commit}
            (args.out / f"{arm.name}-s{t['seed']}.json").write_text(json.dumps(t, indent=1) + "\n")
            by_seed[t["seed"]] = t
        trials = [by_seed[seed] for seed in sorted(by_seed)]
        if trials:
            arms.append(arm_summary(arm.name, trials))
    summary = {"arms": arms}
    short = [f"{a['arm']} has {len(a['seeds'])} of {SEEDS} seeds" for a in arms if len(a["seeds"]) < SEEDS]
    if short:  # a choice on fewer seeds than the default's would read one seed's luck as the arm's
        summary["not_chosen"] = "; ".join(short)
    elif all(MCGILL in a and BUILTIN in a for a in arms) and len(arms) > 1:
        summary["choice"] = choose(arms)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    text = table([a for a in arms if MCGILL in a and BUILTIN in a])
    (args.out / "table.md").write_text(text)
    print(text)
    print("choice:", summary.get("choice") or f"none yet ({summary.get('not_chosen', 'one arm')})")


if __name__ == "__main__":
    main()

"""A sweep's results from its directory: every trial's configuration, curves and results,
their means and spreads per group of seeds (summary.json), the tables, and the page
report/index.html with the paper's training figure. aec_dist.sweep writes the files
read here (SWEEP_FILE, each trial's TRIAL_FILE) and calls write_summary when it ends."""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from aec_dist.report.curves import episodes_to_subpixel, pool_runs, run_config, training_curves
from aec_dist.sim.head import JOINTS

SWEEP_FILE = "sweep.json"
"""The sweep's settings (its base config, grid and trials), written when it starts."""
TRIAL_FILE = "trial.json"
"""Written by a trial when it has finished (training, final evaluation, protocol): its results."""


def group_key(overrides: dict) -> str:
    """The trials whose results are pooled (mean and spread over seeds): all but the seed."""
    return " ".join(f"{k}={v}" for k, v in overrides.items() if k != "seed")


def summarise(sweep_dir: Path) -> dict:
    """Every trial's configuration, curves and results, and per group (all but the seed)
    their means and standard deviations: the summary.json of the sweep."""
    spec = json.loads((sweep_dir / SWEEP_FILE).read_text())
    out_trials, groups = [], {}
    for t in spec["trials"]:
        run_dir = sweep_dir / "trials" / t["name"]
        result = json.loads((run_dir / TRIAL_FILE).read_text()) if (run_dir / TRIAL_FILE).is_file() else None
        curves = training_curves([run_dir])
        run = next(iter(curves.values()))["runs"][0] if curves else None
        record = {"name": t["name"], "overrides": t["overrides"], "run_dir": str(run_dir), "finished": bool(result),
                  "config": run_config(run_dir) or None,
                  "episodes": result["episodes"] if result else (run["test_episode"][-1] if run and run["test_episode"]
                                                                 else 0)}
        if run:
            record["test_curve"] = {"episode": run["test_episode"], **{j: run[f"test_{j}"] for j in JOINTS}}
            record["train_curve"] = {"episode": run["train_episode"], **{j: run[f"train_{j}"] for j in JOINTS}}
            record["episodes_to_stay_below_1"] = episodes_to_subpixel(run)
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
        pooled = pool_runs(runs)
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

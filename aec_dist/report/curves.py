"""Training curves from run directories' metrics.jsonl: per reward, pooled over seeds,
the recovery after each --perturb change and when the test error stays sub-pixel."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from aec_dist.interfaces import CURVE_BLOCK
from aec_dist.learner import checkpoint
from aec_dist.logs import read_jsonl
from aec_dist.sim.head import JOINTS


def run_config(run_dir: Path) -> dict:
    """A run's configuration: from its run.json, else its checkpoint ({} when it has neither)."""
    if (run_dir / "run.json").is_file():
        return json.loads((run_dir / "run.json").read_text()).get("config", {})
    try:
        return checkpoint.load(run_dir).config.to_dict()
    except checkpoint.CheckpointError:
        return {}


def training_curves(run_dirs: list[Path]) -> dict:
    """Per reward: episodes, the epsilon-greedy error at episode end (means over blocks of
    CURVE_BLOCK applied episodes) and the test errors, mean and spread over the runs (seeds)."""
    groups: dict[str, list[dict]] = {}
    for run_dir in run_dirs:
        log = run_dir / "metrics.jsonl"
        if not log.is_file():
            continue
        config = run_config(run_dir)
        records = list(read_jsonl(log))
        train = [r for r in records if r.get("applied", True) and "errors/train_pan" in r]
        tests = [r for r in records if "errors/test_pan" in r]
        blocks = [train[i:i + CURVE_BLOCK] for i in range(0, len(train), CURVE_BLOCK)]
        curve = {"run": str(run_dir), "seed": config.get("seed"),
                 "perturbations": [(r["step"], r["perturbation/text"]) for r in records if "perturbation/text" in r],
                 "train_episode": [b[-1]["step"] for b in blocks],
                 "test_episode": [r["step"] for r in tests]}
        large = [r for r in records if "errors/large_test_pan" in r]
        curve["large_episode"] = [r["step"] for r in large]
        for j in JOINTS:
            curve[f"train_{j}"] = [float(np.mean([r[f"errors/train_{j}"] for r in b])) for b in blocks]
            curve[f"test_{j}"] = [r[f"errors/test_{j}"] for r in tests]
            # the 90 % interval over stimuli (records before 2026-12-18 have the mean only), the raw weights
            # beside averaged ones, and the large tests
            for key, name in ((f"test_{j}_ci_lo", f"errors/test_{j}_ci_lo"), (f"test_{j}_ci_hi", f"errors/test_{j}_ci_hi"),
                              (f"test_raw_{j}", f"errors/test_raw_{j}")):
                if tests and all(name in r for r in tests):
                    curve[key] = [r[name] for r in tests]
            for key, suffix in (("", ""), ("_ci_lo", "_ci_lo"), ("_ci_hi", "_ci_hi")):
                curve[f"large_{j}{key}"] = [r[f"errors/large_test_{j}{suffix}"] for r in large]
        curve["recovery"] = [recovery(tests, step, text, next_step)
                             for (step, text), next_step in zip(curve["perturbations"],
                                                                [s for s, _ in curve["perturbations"][1:]] + [None])]
        groups.setdefault(str(config.get("reward", "?")), []).append(curve)
    out = {}
    for reward, curves in groups.items():
        summary: dict = {"runs": curves, "perturbations": sorted({tuple(p) for c in curves for p in c["perturbations"]}),
                         **pool_runs(curves)}
        summary["episodes_to_subpixel"] = episodes_to_subpixel(summary, "_mean")
        out[reward] = summary
    return out


def pool_runs(curves: list[dict]) -> dict:
    """Mean and spread over runs (seeds) of their training and test curves, over the
    points all of them have: {kind}_episode, {kind}_{joint}_mean and _std."""
    out: dict = {}
    for kind in ("train", "test"):
        n = min(len(c[f"{kind}_episode"]) for c in curves)
        out[f"{kind}_episode"] = curves[0][f"{kind}_episode"][:n]
        for j in JOINTS:
            values = np.array([c[f"{kind}_{j}"][:n] for c in curves])
            out[f"{kind}_{j}_mean"] = values.mean(axis=0).tolist()
            out[f"{kind}_{j}_std"] = values.std(axis=0).tolist()
    return out


def recovery(tests: list[dict], step: int, text: str, until: int | None) -> dict:
    """Around a --perturb change at `step`: the last test error before it, the episodes
    after it until every joint's test error stays below 1 (None: not within the run, or
    before the next change), and the last test error before the next change."""
    before = [r for r in tests if r["step"] < step]
    after = [r for r in tests if r["step"] >= step and (until is None or r["step"] < until)]
    below = first_staying_below([r["step"] for r in after], [max(r[f"errors/test_{j}"] for j in JOINTS) for r in after])
    pick = lambda r: {j: r[f"errors/test_{j}"] for j in JOINTS} if r else None  # noqa: E731
    return {"step": step, "perturbation": text, "before": pick(before[-1] if before else None),
            "episodes_to_stay_below_1": None if below is None else below - step, "last": pick(after[-1] if after else None)}


def first_staying_below(episodes: list[int], values: list[float], threshold: float = 1.0) -> int | None:
    """The first episode from which every later value is below threshold (None: never)."""
    first = None
    for e, v in zip(episodes, values):
        first = (first if first is not None else e) if v < threshold else None
    return first


def episodes_to_subpixel(curve: dict, suffix: str = "") -> dict:
    """Per joint and for all: the first tested episode from which the test error stays < 1,
    in one run's curve (test_{joint}) or a pooled one (suffix "_mean")."""
    episodes = curve["test_episode"]
    return {name: first_staying_below(episodes, values) for name, values in
            [(j, curve[f"test_{j}{suffix}"]) for j in JOINTS]
            + [("all", [max(v) for v in zip(*(curve[f"test_{j}{suffix}"] for j in JOINTS))] if episodes else [])]}

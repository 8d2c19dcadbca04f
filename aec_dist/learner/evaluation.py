"""The evaluation protocol of SPEC §9, as functions returning plain JSON-serialisable data.

All on the fixed test stimuli with the screen at the evaluation distance (2 m), greedy
policy, one joint's error set at a time with the other two at 0; for pan/tilt errors the
eyes start at rest and the screen moves at -error. During a run all three joints act
(the whole agent behaves, as it would in use); the tested joint's error is reported.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from aec_dist.interfaces import STAT_SUFFIXES
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import CRITIC_PATHWAY
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import ACTIONS, JOINTS

PAPER_STARTS = tuple(e for e in np.round(np.arange(-4.0, 4.01, 0.5), 2).tolist() if e != 0)
"""The test's 16 start errors, ±0.5 ... ±4 (the paper's figure caption, the authors' test configuration)."""
SPEC_STARTS = (-4.0, -2.0, 2.0, 4.0)
"""The 4 starts of the paper's text and of this project's earlier results: the `_4start` value."""
CONTROLLED_ERRORS = tuple(np.round(np.arange(-8.0, 8.01, 0.5), 2).tolist())
BEHAVIOUR_STARTS = tuple(np.round(np.arange(-4.0, 4.01, 0.5), 2).tolist())
BOOTSTRAP_RESAMPLES = 2000
CONFIDENCE = 0.90
EVAL_FRAME_CACHE = 30_000
"""Retina frames a periodic evaluator's simulator keeps between evaluations (~360 MB, 12 KiB
each; see BinocularHeadEnv's frame_cache): a periodic test renders up to 20 x 48 x 11 =
10 560, and the raw weights' test beside the averaged ones repeats most of them; the report's
protocol (aec_dist.report.protocol) keeps them across its sets and test."""

Progress = Callable[[int, int], None] | None


def _lockstep(env: BinocularHeadEnv, agent: Agent, cases: list[tuple[str, float]], stimulus: int,
              distance: float, iterations: int) -> list[list[float]]:
    """For each (joint, start error): that joint's error at iterations 0..iterations under
    the greedy policy. All cases show the same stimulus and play in lockstep: one batched
    look per iteration (the same greedy actions as one look per case), one simulator whose
    state switches between the cases (renders are per case, the texture is loaded once).
    The last iteration's move renders nothing: no decision reads what it shows."""
    states, trajectories = [], []
    for joint, error in cases:
        env.reset(options={"stimulus": stimulus, "distance": distance, f"{joint}_error": error})
        trajectories.append([env.errors()[joint]])
        states.append(env.episode_state())
    for t in range(iterations):
        q = agent.look(np.stack([s.magno for s in states])).q  # (cases, 3 joints, 9)
        last = t == iterations - 1
        for i, (joint, _) in enumerate(cases):
            env.restore(states[i])
            if last:
                env.move(q[i].argmax(axis=1))
            else:
                env.step(q[i].argmax(axis=1))
                states[i] = env.episode_state()
            trajectories[i].append(env.errors()[joint])
    return trajectories


def _runs(env, agent, starts, n_stimuli, distance, iterations, progress: Progress, first_stimulus: int = 0):
    """errors[joint][start][stimulus] = trajectory; per stimulus, all joints and starts in lockstep."""
    out = {j: [[None] * n_stimuli for _ in starts] for j in JOINTS}
    cases = [(joint, start) for joint in JOINTS for start in starts]
    for k in range(n_stimuli):
        for (joint, start), trajectory in zip(cases, _lockstep(env, agent, cases, first_stimulus + k, distance,
                                                                iterations)):
            out[joint][starts.index(start)][k] = trajectory
        if progress:
            progress((k + 1) * len(cases), n_stimuli * len(cases))
    return out


def test_runs(env: BinocularHeadEnv, agent: Agent, stimuli: range, *, distance: float = 2.0, iterations: int = 10,
              starts: tuple[float, ...] = PAPER_STARTS) -> dict:
    """The test's runs on a range of its stimuli (runs[joint][start][stimulus] = trajectory):
    a part of a test split over processes (each run is deterministic, so the parts joined
    with join_runs are the whole test's runs, to the bit)."""
    return _runs(env, agent, starts, len(stimuli), distance, iterations, None, first_stimulus=stimuli.start)


def join_runs(parts: list[dict]) -> dict:
    """Parts of test_runs on consecutive stimulus ranges, in order, as one test's runs."""
    return {j: [[t for part in parts for t in part[j][i]] for i in range(len(parts[0][j]))] for j in JOINTS}


def split_stimuli(n_stimuli: int, parts: int) -> list[range]:
    """Stimuli 0..n-1 in `parts` consecutive ranges of (nearly) equal size (none empty)."""
    parts = max(1, min(parts, n_stimuli))
    edges = [round(i * n_stimuli / parts) for i in range(parts + 1)]
    return [range(a, b) for a, b in zip(edges, edges[1:])]


def bootstrap_interval(per_stimulus: np.ndarray, confidence: float = CONFIDENCE,
                       resamples: int = BOOTSTRAP_RESAMPLES) -> tuple[float, float, float]:
    """The percentile bootstrap interval of the mean over stimuli (stimuli resampled with
    replacement; each stimulus's mean over the fixed starts), and the bootstrap sd of that
    mean. Seeded: the same errors give the same interval."""
    per_stimulus = np.asarray(per_stimulus, dtype=float)
    n = len(per_stimulus)
    if n < 2:
        m = float(per_stimulus.mean()) if n else float("nan")
        return m, m, 0.0
    means = per_stimulus[np.random.default_rng(0).integers(0, n, (resamples, n))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(lo), float(hi), float(means.std())


def summarise(final: np.ndarray, starts: tuple[float, ...]) -> dict:
    """The test's statistics for one joint. final: (starts, stimuli) absolute errors after
    the test's iterations. mean is the paper's figure statistic (every start, every
    stimulus), mean_4start the same on SPEC_STARTS only; within_1 the fraction of runs
    below 1; ci_lo/ci_hi the CONFIDENCE bootstrap interval of the mean over stimuli."""
    final = np.abs(np.asarray(final, dtype=float))
    per_stimulus = final.mean(axis=0)
    lo, hi, sd = bootstrap_interval(per_stimulus)
    four = [i for i, s in enumerate(starts) if s in SPEC_STARTS]
    return {"mean": float(final.mean()), "mean_4start": float(final[four].mean()) if four else float("nan"),
            "median": float(np.median(final)), "within_1": float((final < 1).mean()), "ci_lo": lo, "ci_hi": hi,
            "sd_of_mean": sd, "n_stimuli": int(final.shape[1]),
            "by_start": {str(s): float(v) for s, v in zip(starts, final.mean(axis=1))},
            "by_stimulus": per_stimulus.tolist()}


def test_error(env: BinocularHeadEnv, agent: Agent, *, n_stimuli: int = 20, distance: float = 2.0,
               iterations: int = 10, starts: tuple[float, ...] = PAPER_STARTS, progress: Progress = None,
               first: int = 0) -> dict:
    """The test error (SPEC §9): per joint, the absolute error after `iterations` greedy
    iterations from every start error on each of the first n_stimuli test stimuli (px for
    vergence, px/iteration for pan and tilt; sub-pixel: all < 1). result[joint] is the
    paper's statistic (the mean over starts and stimuli), result["stats"][joint] its
    median, fraction within 1, bootstrap interval and the 4-start value, result["final"]
    [joint][start][stimulus] every run's error. With first > 0, result["first"] is the
    same test on the first `first` stimuli, from the same runs: a large test gives the
    periodic one's value without running it again (every run is deterministic)."""
    runs = _runs(env, agent, starts, n_stimuli, distance, iterations, progress)
    return result_of_runs(runs, starts=starts, distance=distance, iterations=iterations, first=first)


def result_of_runs(runs: dict, *, starts: tuple[float, ...] = PAPER_STARTS, distance: float = 2.0,
                   iterations: int = 10, first: int = 0) -> dict:
    """test_error's result from the runs (test_runs, join_runs)."""
    n_stimuli = len(runs[JOINTS[0]][0])
    result = _result(runs, starts, n_stimuli, distance, iterations)
    if first:
        k = min(first, n_stimuli)
        result["first"] = _result({j: [row[:k] for row in runs[j]] for j in JOINTS}, starts, k, distance, iterations)
    return result


def _result(runs: dict, starts: tuple[float, ...], n_stimuli: int, distance: float, iterations: int) -> dict:
    result: dict = {"starts": list(starts), "n_stimuli": n_stimuli, "distance": distance, "iterations": iterations,
                    "stats": {}, "final": {}}
    fours = [i for i, s in enumerate(starts) if abs(s) == 4]
    for joint in JOINTS:
        trajectories = np.abs(np.array(runs[joint]))  # (starts, stimuli, iterations + 1)
        final = trajectories[:, :, -1]
        result["final"][joint] = final.tolist()
        result["stats"][joint] = summarise(final, tuple(starts))
        # the paper's "errors of 4 removed in one or two iterations", from the same runs
        result["stats"][joint]["by_iteration"] = {
            "mean_abs": trajectories.mean(axis=(0, 1)).tolist(),  # the paper's behaviour statistic
            "within_1": (trajectories < 1).mean(axis=(0, 1)).tolist(),
            "from_4_within_1": (trajectories[fours] < 1).mean(axis=(0, 1)).tolist() if fours else []}
        result[joint] = result["stats"][joint]["mean"]
    return result


def labelled(results: dict[str, dict], **labels) -> dict:
    """One evaluation's result: the tested weights' test ("averaged" with --ema-decay, else
    "raw"), the raw weights' beside it under "raw", and the labels."""
    kind, *_ = results
    result = {**results[kind], "weights": kind, **labels}
    if kind != "raw" and "raw" in results:
        result["raw"] = results["raw"]
    return result


def split_first(results: dict[str, dict], **labels) -> tuple[dict[str, dict], dict | None]:
    """Take test_error(first=...)'s "first" out of each weight set's result: (results without
    it, the labelled periodic result from the same runs, or None without "first")."""
    firsts = {kind: {**r.pop("first"), **({"version": r["version"]} if "version" in r else {})}
              for kind, r in results.items() if "first" in r}
    return results, labelled(firsts, large=False, **labels) if firsts else None


def test_record(result: dict) -> dict[str, float]:
    """An evaluation's numbers for the log (the Evaluator's result: a test_error result with
    "large", and "raw" for the raw weights tested beside averaged ones): errors/test_{joint}
    {suffix} for a periodic test of the tested weights, errors/large_test_... for a large
    one, and errors/test_raw_... / errors/large_test_raw_... for the raw weights."""
    prefix = "large_test" if result.get("large") else "test"
    out: dict[str, float] = {}
    for name, stats in [(prefix, result["stats"])] + ([(f"{prefix}_raw", result["raw"]["stats"])]
                                                       if result.get("raw") else []):
        for j in JOINTS:
            out.update({f"errors/{name}_{j}{suffix}": float(stats[j][key]) for key, suffix in STAT_SUFFIXES.items()})
    return out


def controlled_error_set(env: BinocularHeadEnv, agent: Agent, *, n_stimuli: int = 20, distance: float = 2.0,
                         errors: tuple[float, ...] = CONTROLLED_ERRORS, progress: Progress = None) -> dict:
    """For each joint and error: the reconstruction error of the joint's pathway at each
    scale and the critic's preferred (greedy) action, per stimulus."""
    result: dict = {"errors": list(errors), "n_stimuli": n_stimuli, "distance": distance,
                    "actions": ACTIONS.tolist()}
    total, done = len(JOINTS) * n_stimuli, 0
    for j, joint in enumerate(JOINTS):
        pathway = CRITIC_PATHWAY[joint]
        fine, coarse, greedy, q_values = [], [], [], []
        for k in range(n_stimuli):
            row_f, row_c, row_a, row_q = [], [], [], []
            for e in errors:
                env.reset(options={"stimulus": k, "distance": distance, f"{joint}_error": e})
                look = agent.look(env.magno())
                row_f.append(look.loss[f"{pathway}_fine"])
                row_c.append(look.loss[f"{pathway}_coarse"])
                row_a.append(int(look.q[j].argmax()))
                row_q.append(look.q[j].tolist())
            fine.append(row_f)
            coarse.append(row_c)
            greedy.append(row_a)
            q_values.append(row_q)
            done += 1
            if progress:
                progress(done, total)
        result[joint] = {"pathway": pathway, "recon_fine": fine, "recon_coarse": coarse,
                         "recon": ((np.array(fine) + np.array(coarse)) / 2).tolist(),
                         "greedy_action_index": greedy, "q": q_values}
    return result


def behaviour_set(env: BinocularHeadEnv, agent: Agent, *, n_stimuli: int = 20, distance: float = 2.0,
                  iterations: int = 20, starts: tuple[float, ...] = BEHAVIOUR_STARTS,
                  progress: Progress = None) -> dict:
    """Each joint's error over `iterations` greedy iterations from every start error:
    trajectories[joint][start][stimulus] = [e_0, ..., e_iterations]."""
    runs = _runs(env, agent, starts, n_stimuli, distance, iterations, progress)
    return {"starts": list(starts), "n_stimuli": n_stimuli, "distance": distance, "iterations": iterations,
            "trajectories": runs}

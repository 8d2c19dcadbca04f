"""SPEC §9 on one set of weights, and the paper's claims about it as numbers."""

from __future__ import annotations

import time

import numpy as np

from aec_dist.config import Config
from aec_dist.learner import evaluation
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import init_weights
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import ACTIONS, JOINTS


class Progress:
    """Prints a long set's progress, at most every 2 s: the protocol takes minutes."""

    def __init__(self, what: str):
        self.what, self.start, self.last = what, time.time(), 0.0

    def __call__(self, done: int, total: int) -> None:
        now = time.time()
        if now - self.last >= 2 or done == total:
            self.last = now
            print(f"  {self.what}: {done}/{total} ({now - self.start:.0f} s)", flush=True)


def run_protocol(config: Config, weights: np.ndarray, n_stimuli: int, test_stimuli: int | None = None,
                 test: dict | None = None) -> dict:
    """All of SPEC §9 for these weights, and the controlled-error set of random weights:
    the test on test_stimuli stimuli (default: the large test's, config.eval_large_stimuli;
    or `test`, the same weights' test made already: a run's final large test), the
    controlled-error and behaviour sets on n_stimuli. One simulator with a frame cache plays
    them all, the sets first: the random weights see the controlled set's frames again, and
    the test's first 10 iterations on the sets' stimuli are mostly the behaviour set's."""
    env = BinocularHeadEnv(config, frame_cache=evaluation.EVAL_FRAME_CACHE)
    agent = Agent.from_weights(weights, config.network)
    d = config.eval_distance
    try:
        print("controlled-error set", flush=True)
        controlled = evaluation.controlled_error_set(env, agent, n_stimuli=n_stimuli, distance=d,
                                                     progress=Progress("controlled errors"))
        print("random-weight baseline", flush=True)
        random_net, _ = init_weights(config.seed + 1_000, config.network)
        random = evaluation.controlled_error_set(env, Agent(random_net), n_stimuli=n_stimuli, distance=d,
                                                 progress=Progress("random weights"))
        print("behaviour set", flush=True)
        behaviour = evaluation.behaviour_set(env, agent, n_stimuli=n_stimuli, distance=d,
                                             progress=Progress("behaviour"))
        behaviour["pan_tilt_range_deg"] = config.pan_tilt_range_deg  # for the figure's caption
        if test is None:
            test = _test(env, agent, config, test_stimuli)
    finally:
        env.close()
    return {"test_error": test, "controlled": controlled, "behaviour": behaviour, "random_controlled": random}


def run_test(config: Config, weights: np.ndarray, test_stimuli: int | None = None) -> dict:
    """The test alone (run_protocol's last part): a checkpoint's numbers, on other images too."""
    env = BinocularHeadEnv(config, frame_cache=evaluation.EVAL_FRAME_CACHE)
    try:
        return _test(env, Agent.from_weights(weights, config.network), config, test_stimuli)
    finally:
        env.close()


def _test(env: BinocularHeadEnv, agent: Agent, config: Config, test_stimuli: int | None) -> dict:
    print("test error", flush=True)
    return evaluation.test_error(env, agent, n_stimuli=test_stimuli or config.eval_large_stimuli,
                                 distance=config.eval_distance, progress=Progress("test error"))


def policy_probabilities(controlled: dict) -> dict:
    """P(action | error) per joint: the share of test stimuli whose greedy action it is."""
    out = {"errors": controlled["errors"], "actions": controlled["actions"],
           "method": "greedy action counted over the test stimuli"}
    for joint in JOINTS:
        greedy = np.array(controlled[joint]["greedy_action_index"])  # (stimuli, errors)
        counts = np.stack([(greedy == a).sum(axis=0) for a in range(len(ACTIONS))])  # (actions, errors)
        out[joint] = (counts / greedy.shape[0]).tolist()
    return out


def claims(results: dict) -> dict:
    """The paper's claims about one trained agent as numbers (per joint, from run_protocol):
    - v_shape: reconstruction error at |error| = 4 over that at 0 (trained, and random
      weights): above 1 once the autoencoder has learnt the zero-error statistics (random: 1);
    - diagonal: the fraction of greedy actions that reduce a non-zero error, |e + a| < |e|
      (an action adds to the error, sim/head.py); a diagonal policy scores near 1;
    - within_1_after_1, _after_2: the fraction of behaviour-set runs (all starts and
      stimuli) whose error is below 1 after one and after two iterations; from_4_...: the
      same for the starts of 4 px (or px/iteration) either way, the paper's "errors of
      4 px are mostly removed in one or two iterations";
    - test_error (with test_ci_lo/hi) and test_from_4_within_1_after_1/_2: the same from the
      protocol's test (the paper's 16 starts on the large test's stimuli), where it has them."""
    controlled, random = results["controlled"], results["random_controlled"]
    errors = np.array(controlled["errors"])
    zero, four, nonzero = errors == 0, np.abs(errors) == 4, errors != 0

    def ratio(recon: list) -> float:
        recon = np.array(recon)  # (stimuli, errors)
        return float(recon[:, four].mean() / recon[:, zero].mean())

    out: dict = {}
    for joint in JOINTS:
        action = ACTIONS[np.array(controlled[joint]["greedy_action_index"])]  # (stimuli, errors)
        reduces = np.abs(errors + action) < np.abs(errors)
        runs = np.array(results["behaviour"]["trajectories"][joint])  # (starts, stimuli, iterations + 1)
        fours = runs[np.abs(np.array(results["behaviour"]["starts"])) == 4]
        out[joint] = {"v_shape_trained": ratio(controlled[joint]["recon"]), "v_shape_random": ratio(random[joint]["recon"]),
                      "diagonal": float(reduces[:, nonzero].mean()),
                      "within_1_after_1": float((np.abs(runs[:, :, 1]) < 1).mean()),
                      "within_1_after_2": float((np.abs(runs[:, :, 2]) < 1).mean()),
                      "from_4_within_1_after_1": float((np.abs(fours[:, :, 1]) < 1).mean()),
                      "from_4_within_1_after_2": float((np.abs(fours[:, :, 2]) < 1).mean())}
        nonzero_starts = np.array(results["behaviour"]["starts"]) != 0  # the test's 16 starts
        out[joint].update(mean_abs_after_1=float(np.abs(runs[nonzero_starts][:, :, 1]).mean()),
                          mean_abs_after_2=float(np.abs(runs[nonzero_starts][:, :, 2]).mean()))
        stats = results.get("test_error", {}).get("stats", {}).get(joint)
        if stats and "by_iteration" in stats:
            by = stats["by_iteration"]
            out[joint].update(test_error=stats["mean"], test_ci_lo=stats["ci_lo"], test_ci_hi=stats["ci_hi"],
                              test_from_4_within_1_after_1=by["from_4_within_1"][1],
                              test_from_4_within_1_after_2=by["from_4_within_1"][2])
            if "mean_abs" in by:  # (tests before 2026-12-22 kept no mean per iteration)
                out[joint].update(test_mean_abs_after_1=by["mean_abs"][1], test_mean_abs_after_2=by["mean_abs"][2])
    return out


def summaries(results: dict) -> dict:
    """run_protocol's sets as the paper's figures draw them, small enough for a result file:
    per joint, the behaviour set's mean and sd of |error| over stimuli per start and
    iteration, and the controlled-error set's mean reconstruction error over stimuli per
    error, trained and random weights."""
    behaviour, controlled, random = results["behaviour"], results["controlled"], results["random_controlled"]
    out: dict = {"behaviour": {"starts": behaviour["starts"], "iterations": behaviour["iterations"],
                               "n_stimuli": behaviour["n_stimuli"]},
                 "controlled": {"errors": controlled["errors"], "n_stimuli": controlled["n_stimuli"]}}
    for joint in JOINTS:
        runs = np.abs(np.array(behaviour["trajectories"][joint]))  # (starts, stimuli, iterations + 1)
        out["behaviour"][joint] = {"mean": runs.mean(axis=1).tolist(), "sd": runs.std(axis=1).tolist()}
        out["controlled"][joint] = {"trained": np.mean(controlled[joint]["recon"], axis=0).tolist(),
                                    "random": np.mean(random[joint]["recon"], axis=0).tolist()}
    return out

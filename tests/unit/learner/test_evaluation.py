"""The SPEC §9 protocol, checked with agents whose answers are known."""

import json

import numpy as np
import pytest

from aec_dist.config import Config
from aec_dist.learner import evaluation
from aec_dist.learner.agent import Agent, Look
from aec_dist.learner.evaluation import behaviour_set, controlled_error_set
from aec_dist.learner.networks import init_weights
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import ACTIONS


class Oracle(Agent):
    """Cheats with the ground truth: picks, per joint, the action that zeroes its error.
    The evaluation looks at a batch of observations from episodes played in lockstep, so
    the oracle remembers the ground truth behind every observation the simulator made."""

    def __init__(self, env):
        super().__init__(init_weights(0)[0])
        self.truth: dict[bytes, np.ndarray] = {}
        for name in ("reset", "step"):
            original = getattr(env, name)

            def recorded(*args, _original=original, **kwargs):
                out = _original(*args, **kwargs)
                self.truth[env.magno().tobytes()] = np.array(list(env.errors().values()))
                return out

            setattr(env, name, recorded)

    def look(self, magno):
        batch = magno.reshape(-1, *magno.shape[-4:])
        errors = np.stack([self.truth[m.tobytes()] for m in batch])  # (B, 3)
        q = -np.abs(errors[:, :, None] + ACTIONS[None, None, :])
        zero = np.zeros(len(batch))
        loss = {k: zero for k in ("parvo", "magno", "parvo_fine", "parvo_coarse", "magno_fine", "magno_coarse")}
        return Look(q=q if magno.ndim == 5 else q[0], loss=loss)


class Still(Oracle):
    """Always action 0."""

    def look(self, magno):
        look = super().look(magno)
        look.q = np.zeros(look.q.shape)
        look.q[..., 4] = 1.0
        return look


def test_test_error_of_known_policies(stimuli):
    """The paper's test: 16 starts +-0.5 ... +-4 per joint and stimulus. On a simulator with
    the evaluators' frame cache (a still vergence episode shows one frame; test_evaluate
    checks a cached protocol against an uncached one)."""
    assert evaluation.PAPER_STARTS == (-4.0, -3.5, -3.0, -2.5, -2.0, -1.5, -1.0, -0.5,
                                       0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0)
    env = BinocularHeadEnv(Config(), stimuli, frame_cache=evaluation.EVAL_FRAME_CACHE)
    try:
        oracle = evaluation.test_error(env, Oracle(env), n_stimuli=1)
        # a still head's errors stay at their starts: 2 iterations give the statistics that 10 would
        still = evaluation.test_error(env, Still(env), n_stimuli=2, iterations=2)
    finally:
        env.close()
    for joint in ("pan", "tilt", "vergence"):
        assert oracle[joint] == pytest.approx(0.0, abs=1e-9)
        assert oracle["stats"][joint]["within_1"] == 1.0
        s = still["stats"][joint]
        assert still[joint] == s["mean"] == pytest.approx(2.25)  # mean of |start| over the 16 starts
        assert s["mean_4start"] == pytest.approx(3.0)  # mean of |-4|, |-2|, |2|, |4|
        assert s["median"] == pytest.approx(2.25) and s["within_1"] == pytest.approx(2 / 16)  # only +-0.5
        assert s["by_start"]["-4.0"] == pytest.approx(4.0) and s["by_stimulus"] == pytest.approx([2.25, 2.25])
        assert s["ci_lo"] == pytest.approx(2.25) and s["ci_hi"] == pytest.approx(2.25)  # no spread over stimuli
        assert np.array(still["final"][joint]).shape == (16, 2)
    json.dumps(oracle)


def test_the_interval_is_a_bootstrap_over_stimuli():
    rng = np.random.default_rng(5)
    final = np.abs(rng.normal(size=(16, 100))) * rng.uniform(0.2, 2.0, size=100)  # stimuli differ in difficulty
    s = evaluation.summarise(final, evaluation.PAPER_STARTS)
    per_stimulus = final.mean(axis=0)
    assert s["mean"] == pytest.approx(per_stimulus.mean())
    assert s["ci_lo"] < s["mean"] < s["ci_hi"]
    se = per_stimulus.std(ddof=1) / np.sqrt(100)  # the normal approximation it should be close to
    assert s["sd_of_mean"] == pytest.approx(se, rel=0.15)
    assert s["ci_hi"] - s["ci_lo"] == pytest.approx(2 * 1.645 * se, rel=0.2)
    assert evaluation.summarise(final, evaluation.PAPER_STARTS) == s  # seeded: the same errors, the same interval
    four = [i for i, v in enumerate(evaluation.PAPER_STARTS) if v in (-4, -2, 2, 4)]
    assert s["mean_4start"] == pytest.approx(final[four].mean())
    assert s["within_1"] == pytest.approx((final < 1).mean()) and s["median"] == pytest.approx(np.median(final))


def test_a_tests_record_names_every_statistic():
    stats = {j: {"mean": 1.0, "mean_4start": 2.0, "median": 0.5, "within_1": 0.6, "ci_lo": 0.8, "ci_hi": 1.2,
                 "by_start": {}, "by_stimulus": []} for j in ("pan", "tilt", "vergence")}
    periodic = evaluation.test_record({"stats": stats, "large": False})
    assert periodic["errors/test_tilt"] == 1.0 and periodic["errors/test_tilt_4start"] == 2.0
    assert periodic["errors/test_pan_ci_lo"] == 0.8 and periodic["errors/test_vergence_within1"] == 0.6
    assert len(periodic) == 18
    large = evaluation.test_record({"stats": stats, "large": True, "raw": {"stats": stats}})
    assert large["errors/large_test_pan_median"] == 0.5 and large["errors/large_test_raw_pan_ci_hi"] == 1.2
    assert not any(k.startswith("errors/test_") for k in large) and len(large) == 36


def test_sets_are_json_and_shaped(env):
    agent = Agent(init_weights(0)[0])
    calls = []
    ces = controlled_error_set(env, agent, n_stimuli=2, errors=(-1.0, 0.0, 1.0),
                               progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (6, 6)
    assert np.array(ces["vergence"]["recon_fine"]).shape == (2, 3)
    assert np.array(ces["pan"]["q"]).shape == (2, 3, 9)
    assert ces["tilt"]["pathway"] == "magno" and ces["vergence"]["pathway"] == "parvo"
    beh = behaviour_set(env, Oracle(env), n_stimuli=1, iterations=3, starts=(-2.0, 3.0))
    traj = beh["trajectories"]["pan"]
    assert np.array(traj).shape == (2, 1, 4)
    assert traj[1][0][0] == pytest.approx(3.0) and traj[1][0][-1] == pytest.approx(0.0)
    json.dumps(ces)
    json.dumps(beh)


def test_a_large_tests_first_stimuli_are_the_periodic_test(cached_env):
    """The final periodic test is read off the large one's runs: it must be the test itself."""
    env = cached_env
    agent, short = Agent(init_weights(3)[0]), {"starts": evaluation.SPEC_STARTS, "iterations": 4}  # any would do
    large = evaluation.test_error(env, agent, n_stimuli=2, first=1, **short)
    periodic = evaluation.test_error(env, agent, n_stimuli=1, **short)
    assert large.pop("first") == periodic and large["n_stimuli"] == 2
    results, first = evaluation.split_first({"raw": {**large, "first": periodic}}, episode=7)
    assert "first" not in results["raw"] and first["n_stimuli"] == 1 and first["weights"] == "raw"
    assert (first["large"], first["episode"]) == (False, 7)


def sequential_test_error(env, agent, n_stimuli, iterations):
    """The protocol played one episode at a time, one look per iteration (as before the
    lockstep evaluation): the reference the batched evaluation must equal."""
    final = {j: [] for j in ("pan", "tilt", "vergence")}
    for k in range(n_stimuli):
        for joint in final:
            for start in evaluation.SPEC_STARTS:
                env.reset(options={"stimulus": k, "distance": 2.0, f"{joint}_error": start})
                for _ in range(iterations):
                    env.step(agent.look(env.magno()).q.argmax(axis=1))
                final[joint].append(abs(env.errors()[joint]))
    return {j: float(np.mean(v)) for j, v in final.items()}


def test_lockstep_evaluation_equals_one_episode_at_a_time(cached_env):
    """Same weights, same test error to 1e-6, with the evaluation's batched looks (and its
    last iteration moved without a render). On 4 of the starts and 5 iterations: the same code
    for any. The one-at-a-time episodes reuse the lockstep's frames only where they reach the
    same states."""
    env, agent = cached_env, Agent(init_weights(1)[0])
    batched = evaluation.test_error(env, agent, n_stimuli=2, starts=evaluation.SPEC_STARTS, iterations=5)
    sequential = sequential_test_error(env, agent, n_stimuli=2, iterations=5)
    for joint, value in sequential.items():
        assert batched[joint] == pytest.approx(value, abs=1e-6)


def test_a_test_split_into_parts_is_the_whole_test_to_the_bit(env):
    """The final large test runs in parts on several evaluators: the parts' runs, joined,
    give the same result as the test in one process. That it is the same to the bit is also
    the check that evaluation is deterministic: the parts replay, later on the same
    simulator, what the whole test played first (on 4 starts and 4 iterations: the same code
    for any)."""
    agent, short = Agent(init_weights(3)[0]), {"starts": evaluation.SPEC_STARTS, "iterations": 4}
    assert evaluation.split_stimuli(3, 2) == [range(0, 2), range(2, 3)]
    assert evaluation.split_stimuli(5, 9) == [range(i, i + 1) for i in range(5)]
    whole = evaluation.test_error(env, agent, n_stimuli=2, first=1, **short)
    parts = evaluation.split_stimuli(2, 2)
    assert parts == [range(0, 1), range(1, 2)]
    runs = evaluation.join_runs([evaluation.test_runs(env, agent, r, **short) for r in parts])
    joined = evaluation.result_of_runs(runs, first=1, **short)
    assert joined == whole

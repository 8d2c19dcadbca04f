"""The SPEC §9 protocol, checked with agents whose answers are known."""

import json

import numpy as np
import pytest

from aec_dist.learner import evaluation
from aec_dist.learner.agent import Agent, Look
from aec_dist.learner.evaluation import behaviour_set, controlled_error_set
from aec_dist.learner.networks import init_weights
from aec_dist.sim.head import ACTIONS


class Oracle(Agent):
    """Cheats with the ground truth: picks, per joint, the action that zeroes its error."""

    def __init__(self, env):
        super().__init__(init_weights(0)[0])
        self.env = env

    def look(self, magno):
        errors = np.array(list(self.env.errors().values()))
        q = -np.abs(errors[:, None] + ACTIONS[None, :])
        return Look(q=q, loss={"parvo": 0.0, "magno": 0.0, "parvo_fine": 0.0, "parvo_coarse": 0.0,
                               "magno_fine": 0.0, "magno_coarse": 0.0})


class Still(Oracle):
    """Always action 0."""

    def look(self, magno):
        look = super().look(magno)
        look.q = np.zeros((3, 9))
        look.q[:, 4] = 1.0
        return look


def test_test_error_of_known_policies(env):
    oracle = evaluation.test_error(env, Oracle(env), n_stimuli=2)
    still = evaluation.test_error(env, Still(env), n_stimuli=2)
    for joint in ("pan", "tilt", "vergence"):
        assert oracle[joint] == pytest.approx(0.0, abs=1e-9)
        assert still[joint] == pytest.approx(3.0)  # mean of |-4|, |-2|, |2|, |4|
        assert still["by_start"][joint]["-4.0"] == pytest.approx(4.0)
    json.dumps(oracle)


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


def test_evaluation_is_deterministic(env):
    agent = Agent(init_weights(1)[0])
    assert evaluation.test_error(env, agent, n_stimuli=1) == evaluation.test_error(env, agent, n_stimuli=1)

"""The evaluation protocol of SPEC §9, as functions returning plain JSON-serialisable data.

All on the fixed test stimuli with the screen at the evaluation distance (2 m), greedy
policy, one joint's error set at a time with the other two at 0; for pan/tilt errors the
eyes start at rest and the screen moves at -error. During a run all three joints act
(the whole agent behaves, as it would in use); the tested joint's error is reported.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import CRITIC_PATHWAY
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import ACTIONS, JOINTS

TEST_STARTS = (-4.0, -2.0, 2.0, 4.0)
CONTROLLED_ERRORS = tuple(np.round(np.arange(-8.0, 8.01, 0.5), 2).tolist())
BEHAVIOUR_STARTS = tuple(np.round(np.arange(-4.0, 4.01, 0.5), 2).tolist())
EVAL_FRAME_CACHE = 10_000
"""Retina frames a periodic evaluator's simulator keeps between evaluations (~120 MB; see
BinocularHeadEnv's frame_cache)."""

Progress = Callable[[int, int], None] | None


def _lockstep(env: BinocularHeadEnv, agent: Agent, cases: list[tuple[str, float]], stimulus: int,
              distance: float, iterations: int) -> list[list[float]]:
    """For each (joint, start error): that joint's error at iterations 0..iterations under
    the greedy policy. All cases show the same stimulus and play in lockstep: one batched
    look per iteration (the same greedy actions as one look per case), one simulator whose
    state switches between the cases (renders are per case, the texture is loaded once)."""
    states, trajectories = [], []
    for joint, error in cases:
        env.reset(options={"stimulus": stimulus, "distance": distance, f"{joint}_error": error})
        trajectories.append([env.errors()[joint]])
        states.append(env.episode_state())
    for _ in range(iterations):
        q = agent.look(np.stack([s.magno for s in states])).q  # (cases, 3 joints, 9)
        for i, (joint, _) in enumerate(cases):
            env.restore(states[i])
            env.step(q[i].argmax(axis=1))
            trajectories[i].append(env.errors()[joint])
            states[i] = env.episode_state()
    return trajectories


def _runs(env, agent, starts, n_stimuli, distance, iterations, progress: Progress):
    """errors[joint][start][stimulus] = trajectory; per stimulus, all joints and starts in lockstep."""
    out = {j: [[None] * n_stimuli for _ in starts] for j in JOINTS}
    cases = [(joint, start) for joint in JOINTS for start in starts]
    for k in range(n_stimuli):
        for (joint, start), trajectory in zip(cases, _lockstep(env, agent, cases, k, distance, iterations)):
            out[joint][starts.index(start)][k] = trajectory
        if progress:
            progress((k + 1) * len(cases), n_stimuli * len(cases))
    return out


def test_error(env: BinocularHeadEnv, agent: Agent, *, n_stimuli: int = 20, distance: float = 2.0,
               iterations: int = 10, progress: Progress = None) -> dict:
    """Mean absolute error after `iterations` greedy iterations from errors -4, -2, 2, 4,
    per joint (px for vergence, px/iteration for pan and tilt). Sub-pixel: all < 1."""
    runs = _runs(env, agent, TEST_STARTS, n_stimuli, distance, iterations, progress)
    result: dict = {"starts": list(TEST_STARTS), "n_stimuli": n_stimuli, "distance": distance,
                    "iterations": iterations, "by_start": {}, "by_stimulus": {}}
    for joint in JOINTS:
        final = np.abs(np.array([[traj[-1] for traj in per_start] for per_start in runs[joint]]))  # (starts, stimuli)
        result[joint] = float(final.mean())
        result["by_start"][joint] = {str(s): float(v) for s, v in zip(TEST_STARTS, final.mean(axis=1))}
        result["by_stimulus"][joint] = final.mean(axis=0).tolist()
    return result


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

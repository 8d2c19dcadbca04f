"""The evaluator: the test error (SPEC §9) of the newest weights, off the training path.

The launcher asks for an evaluation every `eval_every` episodes (one at a time), a large
one every `eval_large_every` and at the end; the evaluator fetches the newest weights
(and the averaged ones, with --ema-decay), measures, and reports to the parameter
server, which logs the result. It reserves no CPU, so on a full machine it shares the
workers' cores while it runs.
"""

from __future__ import annotations

import time

import numpy as np
import ray
import torch

from aec_dist.config import Config
from aec_dist.interfaces import WeightsTag
from aec_dist.learner.agent import Agent
from aec_dist.learner.evaluation import (
    EVAL_FRAME_CACHE,
    join_runs,
    labelled,
    result_of_runs,
    split_first,
    split_stimuli,
    test_runs,
)
from aec_dist.learner.networks import make_network
from aec_dist.param_server.wire import FETCH_LOST, fetch_weights
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.perturb import Schedule

FETCH_RETRIES = 30
FETCH_RETRY_S = 2.0


class Evaluator:
    def __init__(self, config: Config, server_name: str):
        torch.set_num_threads(1)
        self.config, self.server = config, ray.get_actor(server_name)
        self.env = BinocularHeadEnv(config, frame_cache=EVAL_FRAME_CACHE)
        self.schedule = Schedule(config.perturb)
        self.net = make_network(config.network)
        self.agent = Agent(self.net)

    def evaluate(self, large: bool = False) -> dict:
        """Test the newest weights, labelled with their version and the episode count: the
        periodic test (eval_stimuli stimuli) or a large one (eval_large_stimuli). With
        --ema-decay the averaged weights are the tested policy, and (--eval-raw) the raw
        ones are tested beside them."""
        result = self._test(large)
        ray.get(self.server.report_test.remote(result))
        return result

    def evaluate_final(self, helpers: tuple = ()) -> dict[str, dict]:
        """The final tests: the large one (split over this evaluator and `helpers`, other
        evaluators idle now that training is over), and the periodic one taken from its first
        eval_stimuli stimuli (the same runs: testing them again would repeat them exactly).
        Both reported, the periodic first; {"periodic": ..., "large": ...}."""
        large = self._test(large=True, periodic_too=True, helpers=helpers)
        periodic = large.pop("periodic")
        ray.get(self.server.report_test.remote(periodic))
        ray.get(self.server.report_test.remote(large))
        return {"periodic": periodic, "large": large}

    def test_part(self, weights: list[tuple[str, np.ndarray]], stimuli: range, perturbation: int) -> dict[str, dict]:
        """One part of a test split over evaluators: each weight set's runs on these stimuli."""
        self.env.set_perturbation(self.schedule.state(perturbation))
        out = {}
        for kind, flat in weights:
            self.net.set_flat(flat)
            out[kind] = test_runs(self.env, self.agent, stimuli, distance=self.config.eval_distance)
        return out

    def _fetch(self) -> list[tuple[str, WeightsTag, np.ndarray]]:
        """The tested weights now: the averaged ones with --ema-decay, the raw ones without
        (or beside them, --eval-raw), each with its tag."""
        cfg = self.config
        sources = [("averaged", self.server.averaged_weights)] if cfg.ema_decay else []
        if not cfg.ema_decay or cfg.eval_raw:
            sources.append(("raw", self.server.latest))
        fetched = []
        for kind, source in sources:  # the raw weights after the averaged: their frames are mostly cached
            for _ in range(FETCH_RETRIES):
                tag, ref = ray.get(source.remote())
                try:
                    fetched.append((kind, tag, fetch_weights(ref)))
                    break
                except FETCH_LOST:  # their owner died (a shard; the server with its node): the restarted
                    time.sleep(FETCH_RETRY_S)  # server publishes anew
            else:
                raise RuntimeError(f"the {kind} weights could not be fetched {FETCH_RETRIES} times in a row")
        return fetched

    def _test(self, large: bool, periodic_too: bool = False, helpers: tuple = ()) -> dict:
        start, cpu_start = time.perf_counter(), time.process_time()
        cfg = self.config
        episode = ray.get(self.server.status.remote()).episodes
        perturbation = self.schedule.index_at(episode)  # the head as the workers have it now
        self.env.set_perturbation(self.schedule.state(perturbation))
        fetched = self._fetch()
        parts = split_stimuli(cfg.eval_large_stimuli if large else cfg.eval_stimuli, len(helpers) + 1)
        # the helpers take the first parts (the periodic evaluator, first, has the first stimuli's frames cached)
        pending = [helper.test_part.remote([(kind, flat) for kind, _, flat in fetched], part, perturbation)
                   for helper, part in zip(helpers, parts)]
        mine = {}
        for kind, _, flat in fetched:
            self.net.set_flat(flat)
            mine[kind] = test_runs(self.env, self.agent, parts[-1], distance=cfg.eval_distance)
        done = ray.get(pending)
        results = {}
        for kind, tag, _ in fetched:
            runs = join_runs([part[kind] for part in done] + [mine[kind]])
            results[kind] = result_of_runs(runs, distance=cfg.eval_distance,
                                           first=cfg.eval_stimuli if periodic_too else 0)
            results[kind]["version"] = tag.version
        # the periodic test from the large one's runs costs nothing more: its seconds are the large test's
        results, periodic = split_first(results, episode=episode, perturbation=perturbation, seconds=0.0,
                                        cpu_seconds=0.0)
        result = labelled(results, large=large, episode=episode, perturbation=perturbation, parts=len(parts),
                          seconds=time.perf_counter() - start, cpu_seconds=time.process_time() - cpu_start)
        if periodic is not None:
            result["periodic"] = periodic
        return result


class LargeEvaluator(Evaluator):
    """The large tests' evaluator: the same, in a process named for it (ray::LargeEvaluator)."""


def create(config: Config, server_name: str, run_id: str, node_id: str, kind: str = "periodic"):
    """On the launcher's node, hard-pinned for the parameter server's reason (see there).
    kind "periodic" (the curve's tests), "large" (the large ones: an actor of their own,
    so a long large test never delays the curve's) or "part-K" (a helper of the final test)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    actor_class = ray.remote(Evaluator if kind != "large" else LargeEvaluator)
    return actor_class.options(
        name=f"aec-evaluator-{run_id}" if kind == "periodic" else f"aec-{kind}-evaluator-{run_id}", num_cpus=0,
        max_restarts=-1, max_task_retries=-1,
        scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=node_id, soft=False)).remote(config, server_name)

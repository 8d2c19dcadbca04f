"""The evaluator: the SPEC §9 test error of the newest weights, off the training path.

The launcher asks for an evaluation every `eval_every` episodes (one at a time) and
once at the end; the evaluator fetches the newest weights, measures, and reports to the
parameter server, which logs the result. It reserves no CPU, so on a full machine it
shares the workers' cores while it runs (~20 s per evaluation here).
"""

from __future__ import annotations

import time

import ray
import torch

from aec_dist.config import Config
from aec_dist.learner.agent import Agent
from aec_dist.learner.evaluation import EVAL_FRAME_CACHE, test_error
from aec_dist.learner.networks import AECNet
from aec_dist.param_server.shard import fetch_weights
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.perturb import Schedule


class Evaluator:
    def __init__(self, config: Config, server_name: str):
        torch.set_num_threads(1)
        self.config, self.server = config, ray.get_actor(server_name)
        self.env = BinocularHeadEnv(config, frame_cache=EVAL_FRAME_CACHE)
        self.schedule = Schedule(config.perturb)
        self.net = AECNet()
        self.agent = Agent(self.net)

    def evaluate(self) -> dict:
        """Test the newest weights, labelled with their version and the episode count."""
        start = time.perf_counter()
        episode = ray.get(self.server.status.remote())["counters"]["episodes"]
        tag, ref = ray.get(self.server.latest.remote())
        self.net.set_flat(fetch_weights(ref))
        cfg = self.config
        perturbation = self.schedule.index_at(episode)  # the head as the workers have it now
        self.env.set_perturbation(self.schedule.state(perturbation))
        result = test_error(self.env, self.agent, n_stimuli=cfg.eval_stimuli, distance=cfg.eval_distance)
        result.update(version=tag.version, episode=episode, seconds=time.perf_counter() - start,
                      perturbation=perturbation)
        ray.get(self.server.report_test.remote(result))
        return result


def create(config: Config, server_name: str, run_id: str, node_id: str):
    """On the launcher's node, hard-pinned for the parameter server's reason (see there)."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    actor_class = ray.remote(Evaluator)
    return actor_class.options(
        name=f"aec-evaluator-{run_id}", num_cpus=0, max_restarts=-1, max_task_retries=-1,
        scheduling_strategy=NodeAffinitySchedulingStrategy(node_id=node_id, soft=False)).remote(config, server_name)

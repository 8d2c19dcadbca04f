"""A simulator worker (SPEC §8): one pybullet simulator and one replay buffer per process.

Loop: take the newest weights by version, play an episode, add its transitions to the
buffer, compute the gradients on one batch, push them (with the version they came
from, and the transitions) to the parameter server. Asking for the newest version is
answered at once (the server's control group never queues behind updates), so a
worker never waits for another. Only with max_staleness 0 does it wait for its own
push to be applied before playing on: the synchronous limit, which reproduces the
single-process trainer exactly.

In learner mode (`--mode learner`) the worker computes no gradient: it draws the batch
from its own seeded stream (the draws the update would have made) and pushes the
episode with it; the server gathers that batch from its mirror of this buffer and
computes the update on its newest weights.

With `--shards K` the gradient goes into this process's object store as K slices, one
per shard, and the push carries their references (each shard fetches its own); the
weights come back as K spans.
"""

from __future__ import annotations

import os
import time

import numpy as np
import ray
import torch

from aec_dist.config import Config, worker_cpus
from aec_dist.interfaces import Push, PushReply, WeightsTag
from aec_dist.learner.agent import Agent, play_episode, worker_rng
from aec_dist.learner.networks import make_network
from aec_dist.learner.replay import ReplayBuffer
from aec_dist.learner.update import compute_gradients
from aec_dist.param_server.modes import mode_of
from aec_dist.param_server.shard import shard_spans
from aec_dist.param_server.wire import WeightsClient, encode_gradient
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.perturb import Schedule

FIRST_FETCH_TRIES, FIRST_FETCH_RETRY_S = 30, 2.0
"""A worker's first weights: tries (a push needs the version it played on) and the pause between."""


class SimulatorWorker:
    def __init__(self, config: Config, index: int, server_name: str):
        torch.set_num_threads(config.torch_threads)
        self.config, self.index = config, index
        self.server = ray.get_actor(server_name)
        self.env = BinocularHeadEnv(config)
        self.net = make_network(config.network)
        self.agent = Agent(self.net)
        self.mode = mode_of(config)
        self.spans = shard_spans(self.mode.shards, self.net) if self.mode.shards > 1 else []  # a slice each
        # in learner mode the buffer only draws batches (the learner gathers them from its mirror)
        self.buffer = ReplayBuffer(config.buffer_size, patches=self.mode.worker_buffer_patches)
        self.restarts = 0  # as the server counts them: a new process cannot know
        hello = ray.get(self._register())
        if hello["mirror"] is not None:  # a restarted worker (or a continued run's) keeps its experience
            self.buffer.load_state(hello["mirror"])
        self.schedule = Schedule(config.perturb)
        self._perturb(hello["perturbation"])  # the state the run is in now (a restart, a resize)
        self.restarts = hello["restarts"]
        self.rng = worker_rng(config.seed, index, self.restarts, hello["resumed_at"])
        self.weights = WeightsClient(self.net)
        for _ in range(FIRST_FETCH_TRIES):  # a worker starting while a shard is dead: the server republishes
            self._adopt(*ray.get(self.server.latest.remote()))
            if self.weights.tag is not None:
                break
            time.sleep(FIRST_FETCH_RETRY_S)

    def _perturb(self, index: int) -> None:
        """The --perturb change in force at the server's episode count, from the next episode on."""
        self.env.set_perturbation(self.schedule.state(index))

    def _register(self):
        return self.server.register.remote(self.index, ray.get_runtime_context().get_node_id(), os.getpid(),
                                           self.restarts)

    def _adopt(self, tag: WeightsTag, ref: list) -> None:
        """Load `tag`'s weights if they are newer than those held (or from a restarted server;
        if their owner died, the server or a shard, these are kept until the next reply)."""
        if self.weights.update(tag, ref) == "restarted":
            # the new server knows nothing of this worker: introduce it (and its restart count), send the buffer
            self._register()
            restored = self.server.restore_mirror.remote(self.index, self.buffer.state())
            if self.mode.learner:  # the learner gathers this worker's next batch from it: wait
                ray.get(restored)

    def _settle(self, pending, adopt: bool) -> bool:
        """Wait for the reply of the push in flight; False when the run is over. Only the
        synchronous loop takes the reply's weights: the asynchronous one asks for the newest
        at the top of its loop anyway (one 4.5 MB fetch per episode, not two)."""
        if pending is None:
            return True
        reply: PushReply = ray.get(pending)
        self._perturb(reply.perturbation)
        if adopt:
            self._adopt(reply.latest, reply.weights_ref)
        return not reply.stop

    def run(self) -> int:
        """Play and push until the server says stop; returns the episodes this process played."""
        cfg = self.config
        synchronous = cfg.max_staleness == 0
        pending = None  # the push in flight: at most one (backpressure)
        played = 0
        fetch_s = 0.0
        self._push_cpu_s = 0.0
        while True:
            cpu0 = time.process_time()
            if synchronous:
                if not self._settle(pending, adopt=True):
                    return played
                pending = None
            else:
                fetch_start = time.perf_counter()
                self._adopt(*ray.get(self.server.latest.remote()))
                fetch_s = time.perf_counter() - fetch_start
            base = self.weights.tag
            t0 = time.perf_counter()
            seed = int(self.rng.integers(2**31)) if played == 0 else None  # then the env's own stream
            episode = play_episode(self.env, self.agent, self.rng, epsilon=cfg.epsilon, reward_kind=cfg.reward,
                                   reward_scale=cfg.reward_scale, seed=seed)
            self.buffer.add(episode.magno, episode.actions, episode.rewards)
            t1 = time.perf_counter()
            if not self.mode.worker_computes_gradients:  # the learner computes the update on the batch drawn here
                grad, metrics, drawn, sharded = None, {}, self.buffer.draw(self.rng, cfg.batch_size), {}
            else:
                grad, metrics = compute_gradients(self.net, self.buffer.sample(self.rng, cfg.batch_size),
                                                  cfg.precision, huber_delta=cfg.huber_delta,
                                                  critic_clip=cfg.critic_clip, impl=cfg.update_impl)
                encoded, drawn, sharded = encode_gradient(grad, cfg.wire), None, {}
                if self.spans:  # each shard fetches its slice from this process's object store
                    sharded = {"gradient_refs": [ray.put(encoded[lo:hi]) for lo, hi in self.spans],
                               "gradient_max": float(np.abs(grad).max())}
                grad = None if self.spans else encoded
            t2 = time.perf_counter()
            if not self._settle(pending, adopt=False):
                return played
            t3 = time.perf_counter()
            # Wall times (they include waiting for the CPU when the cores are shared) and this
            # process's CPU time for the cycle (with the previous push's serialisation).
            summary = {**episode.summary(), **metrics, "perf/episode_s": t1 - t0,
                       "perf/reply_wait_s": t3 - t2, "perf/fetch_s": fetch_s,
                       "perf/cycle_cpu_s": time.process_time() - cpu0 + self._push_cpu_s}
            if self.mode.worker_computes_gradients:  # (in learner mode the server records perf/learner_update_s)
                summary["perf/gradient_s"] = t2 - t1
            cpu0 = time.process_time()
            pending = self.server.push.remote(Push(worker=self.index, base=base, gradient=grad,
                                                   magno=episode.magno, actions=episode.actions,
                                                   rewards=episode.rewards, summary=summary, batch=drawn,
                                                   sent_at=time.time(), **sharded))
            self._push_cpu_s = time.process_time() - cpu0
            played += 1


def create(config: Config, index: int, server_name: str, placement_group, bundle: int, run_id: str):
    """Worker `index` in bundle `bundle` of a placement group of the run (cpus_per_worker each)."""
    from ray.util.scheduling_strategies import PlacementGroupSchedulingStrategy

    actor_class = ray.remote(SimulatorWorker)
    return actor_class.options(
        name=f"aec-worker-{index}-{run_id}", num_cpus=worker_cpus(config.cpus_per_worker), max_restarts=-1,
        max_task_retries=-1,
        scheduling_strategy=PlacementGroupSchedulingStrategy(placement_group, placement_group_bundle_index=bundle),
    ).remote(config, index, server_name)

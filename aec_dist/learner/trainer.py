"""The single-process trainer (no Ray): play an episode, store it, one update, repeat.

It is the reference the distributed trainer is measured and checked against, and what
tests train with. Same seed, same config: the same weights, bit for bit (one process,
deterministic torch CPU kernels at a fixed thread count); and a run checkpointed, restored
and trained on is that run, bit for bit: the checkpoint holds its replay buffer and the
states of its random streams.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from aec_dist.config import Config
from aec_dist.learner import checkpoint
from aec_dist.learner.agent import Agent, play_episode, worker_rng
from aec_dist.learner.evaluation import EVAL_FRAME_CACHE, labelled, split_first, test_error, test_record
from aec_dist.learner.networks import init_weights
from aec_dist.learner.optimiser import Adam, Polyak, lr_factor_at
from aec_dist.learner.replay import ReplayBuffer
from aec_dist.learner.update import compute_gradients
from aec_dist.logs import Logger
from aec_dist.sim.env import BinocularHeadEnv, generator
from aec_dist.sim.head import JOINTS
from aec_dist.sim.perturb import Schedule


class Trainer:
    def __init__(self, config: Config, logger: Logger | None = None):
        torch.set_num_threads(config.torch_threads)
        self.config = config
        self.logger = logger
        self.net, weights = init_weights(config.seed, config.network)
        self.flat = weights.flat
        self.version = 0
        self.episodes = 0
        self.adam = Adam(self.net.sizes, self.net.n_ae_params, config.ae_lr, config.critic_lr)
        self.average = Polyak(self.flat, config.ema_decay) if config.ema_decay else None
        self.buffer = ReplayBuffer(config.buffer_size, patches=True)
        self.rng = worker_rng(config.seed, 0)  # the same stream as distributed worker 0
        self.env = BinocularHeadEnv(config)
        self.eval_env = BinocularHeadEnv(config, stimuli=self.env.stimuli, frame_cache=EVAL_FRAME_CACHE)
        self.agent = Agent(self.net)
        self.schedule = Schedule(config.perturb)
        self.last_test: dict | None = None
        self._seeded = False

    def train_episode(self) -> dict[str, float]:
        """One episode, its transitions into the buffer, one update on one batch."""
        cfg = self.config
        t0 = time.perf_counter()
        # The first episode seeds the environment; later ones continue its own stream.
        seed, self._seeded = (None if self._seeded else int(self.rng.integers(2**31))), True
        self.env.set_perturbation(self.schedule.at(self.episodes))
        episode = play_episode(self.env, self.agent, self.rng, epsilon=cfg.epsilon, reward_kind=cfg.reward,
                               reward_scale=cfg.reward_scale, seed=seed)
        self.buffer.add(episode.magno, episode.actions, episode.rewards)
        t1 = time.perf_counter()
        batch = self.buffer.sample(self.rng, cfg.batch_size)
        grad, metrics = compute_gradients(self.net, batch, cfg.precision, huber_delta=cfg.huber_delta,
                                          critic_clip=cfg.critic_clip, impl=cfg.update_impl)
        metrics["grads/lr_factor"] = lr_factor_at(cfg, self.version + 1)
        self.adam.step(self.flat, grad, metrics["grads/lr_factor"])
        if self.average is not None:
            self.average.update(self.flat)
        self.net.set_flat(self.flat)
        self.version += 1
        self.episodes += 1
        t2 = time.perf_counter()
        metrics.update(episode.summary())
        metrics.update({"perf/episode_s": t1 - t0, "perf/update_s": t2 - t1})
        return metrics

    def evaluate(self, progress: Callable[[int, int], None] | None = None, large: bool = False,
                 periodic_too: bool = False) -> dict:
        """The test of the tested policy (the averaged weights with --ema-decay; the raw ones
        beside them with --eval-raw), as the distributed evaluator reports it; with
        periodic_too (a large test), result["periodic"] is the periodic test from its runs."""
        cfg = self.config
        n = cfg.eval_large_stimuli if large else cfg.eval_stimuli
        weights = ([("averaged", self.average.avg)] if self.average is not None else []) + (
            [("raw", self.flat)] if self.average is None or cfg.eval_raw else [])
        tested: dict[str, dict] = {}
        for kind, flat in weights:
            # equal weights (the averaged and raw ones before the first update) play the same runs
            twin = next((k for k, f in weights if k in tested and np.array_equal(f, flat)), None)
            tested[kind] = copy.deepcopy(tested[twin]) if twin else test_error(
                self.eval_env, self.agent if kind == "raw" else Agent.from_weights(flat, cfg.network), n_stimuli=n,
                distance=cfg.eval_distance, progress=progress, first=cfg.eval_stimuli if periodic_too else 0)
        tested, periodic = split_first(tested, episode=self.episodes, version=self.version)
        self.last_test = labelled(tested, large=large, episode=self.episodes, version=self.version)
        if periodic is not None:
            self.last_test["periodic"] = periodic
        return self.last_test

    def run(self, episodes: int | None = None, progress: bool = True) -> dict | None:
        """Train until `episodes` (default: config.episodes), testing every eval_every
        episodes and at the end. Returns the last test result."""
        cfg = self.config
        total = cfg.episodes if episodes is None else episodes
        start, last_print = time.perf_counter(), 0.0
        self._log_test()
        while self.episodes < total:
            metrics = self.train_episode()
            if self.logger:
                self.logger.write(metrics, self.episodes)
            if cfg.eval_every and self.episodes % cfg.eval_every == 0 and self.episodes < total:
                self._log_test()
            now = time.perf_counter()
            if progress and now - last_print >= cfg.log_every:
                last_print = now
                rate = self.episodes / (now - start)
                test = self.last_test or {}
                print(f"episode {self.episodes}/{total}  {rate:.2f} episodes/s  "
                      f"ae parvo {metrics['losses/ae_parvo']:.4f} magno {metrics['losses/ae_magno']:.4f}  "
                      f"test@{test.get('episode', '-')} " + " ".join(f"{j} {test.get(j, float('nan')):.2f}" for j in JOINTS),
                      flush=True)
        if total:  # the final periodic test comes from the large one's runs
            self._log_test(large=True)
        return self.last_test

    def _log_test(self, large: bool = False) -> None:
        t = time.perf_counter()
        test = self.evaluate(large=large, periodic_too=large)
        periodic = test.pop("periodic", None)
        if self.logger:
            if periodic is not None:
                self.logger.write({**test_record(periodic), "perf/eval_s": 0.0}, self.episodes)
            self.logger.write({**test_record(test), "perf/eval_s": time.perf_counter() - t}, self.episodes)

    # --- checkpoints ---
    def checkpoint(self) -> checkpoint.Checkpoint:
        """Everything the next episodes depend on: weights, Adam, the averaged weights, the
        replay buffer (as worker 0's) and the random streams (between episodes)."""
        streams = {"rng": self.rng.bit_generator.state, "env": self.env.stream_state(), "seeded": self._seeded}
        return checkpoint.Checkpoint(config=self.config, version=self.version, weights=self.flat.copy(),
                                     adam=self.adam.state_dict(), layout=self.net.layout,
                                     counters={"episodes": self.episodes},
                                     averaged=None if self.average is None else self.average.avg.copy(),
                                     replay={0: self.buffer.state()}, streams=streams)

    def save(self, path: str | Path) -> Path:
        return checkpoint.save(self.checkpoint(), path)

    def restore(self, ckpt: checkpoint.Checkpoint) -> None:
        """Go on from `ckpt` as the run it was taken from would have: weights, Adam state,
        counters, replay buffer and random streams. From a checkpoint without streams (a
        distributed run's) the stream is a new one, keyed on its episode count: no draw of the
        run's first episodes is made again; without a replay buffer, the buffer starts empty."""
        self.flat = ckpt.weights.copy()
        self.net.set_flat(self.flat)
        self.adam.load_state_dict(ckpt.adam)
        self.version = ckpt.version
        if self.config.ema_decay:
            self.average = Polyak(self.flat if ckpt.averaged is None else ckpt.averaged, self.config.ema_decay,
                                  updates=ckpt.version)
        self.episodes = ckpt.counters.get("episodes", 0)
        if 0 in ckpt.replay:
            self.buffer.load_state(ckpt.replay[0])
        if ckpt.streams:
            self.rng = generator(ckpt.streams["rng"])
            self.env.restore_stream(ckpt.streams["env"])
            self._seeded = bool(ckpt.streams["seeded"])
        else:
            self.rng, self._seeded = worker_rng(self.config.seed, 0, 0, resumed_at=self.episodes), False

    def close(self) -> None:
        self.env.close()
        self.eval_env.close()

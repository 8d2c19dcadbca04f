"""Acting: greedy / epsilon-greedy actions, the intrinsic reward, one episode (SPEC §7).

The reward of a transition is computed while the episode is played, by the encoder
weights the actor is acting with (the version it pulled before the episode), and stored
with the transition. That is the paper's scheme (the worker that sees l_t and l_t+1
rewards itself), it costs no extra forward pass at update time, and the "new" reward,
a difference of two losses of the same encoder, is insensitive to how far that encoder
has drifted since: its level cancels.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from aec_dist.learner.networks import AECNet, make_network
from aec_dist.learner.update import autoencode, pathway_loss, q_values
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import JOINTS


@dataclass
class Look:
    """What the agent's networks make of one observation."""

    q: np.ndarray
    """(3, 9) Q-values per joint."""
    loss: dict[str, float]
    """Reconstruction loss l per pathway ("parvo", "magno") and per pathway_scale."""


class Agent:
    """Looks and acts in fp32 whatever the update's precision: the reward is a difference
    of two reconstruction losses, small against bf16's resolution."""

    def __init__(self, net: AECNet):
        self.net = net

    @classmethod
    def from_weights(cls, flat: np.ndarray, network: str = "spec") -> Agent:
        """An agent acting with flat weights in the named network's layout (a checkpoint's, a test's)."""
        net = make_network(network)
        net.set_flat(flat)
        return cls(net)

    @torch.no_grad()
    def look(self, magno: np.ndarray) -> Look:
        """magno: (2, 12, 32, 32) uint8 for one observation, or (B, 2, 12, 32, 32)."""
        batched = magno.ndim == 5
        x = torch.from_numpy(magno if batched else magno[None])
        codes, per_sample = autoencode(self.net, x)
        q = torch.stack([v for v in q_values(self.net, codes).values()], dim=1).numpy()
        losses = {k: v.numpy() for k, v in per_sample.items()}
        for pathway in ("parvo", "magno"):
            losses[pathway] = pathway_loss(per_sample, pathway).numpy()
        if not batched:
            return Look(q=q[0], loss={k: float(v[0]) for k, v in losses.items()})
        return Look(q=q, loss=losses)  # type: ignore[arg-type]


def worker_rng(seed: int, index: int, restarts: int = 0, resumed_at: int = 0) -> np.random.Generator:
    """Worker `index`'s random stream: episodes, exploration, batches (the single-process
    trainer is worker 0). A restarted worker draws a new stream, not its first episodes again,
    and so does every worker of a continued run (resumed_at: the episodes of the checkpoint it
    continues): two continuations of one checkpoint draw alike, none replays the run's draws.
    (A fresh run's streams are those of earlier releases.)"""
    key = [seed, index] + ([restarts, resumed_at] if resumed_at else [restarts] if restarts else [])
    return np.random.default_rng(key)


def choose(q: np.ndarray, epsilon: float, rng: np.random.Generator) -> np.ndarray:
    """Greedy per joint; with probability epsilon (drawn per joint) a uniform action."""
    action = q.argmax(axis=-1)
    explore = rng.random(action.shape) < epsilon
    return np.where(explore, rng.integers(0, q.shape[-1], size=action.shape), action)


def reward(kind: str, scale: float, loss_before: float, loss_after: float) -> float:
    """"new": C * (l_t - l_t+1), the improvement of the encoding; "old": -C * l_t+1."""
    if kind == "new":
        return scale * (loss_before - loss_after)
    return -scale * loss_after


@dataclass
class Episode:
    magno: np.ndarray
    """(T, 2, 12, 32, 32) uint8: the state s_t of each transition."""
    actions: np.ndarray
    """(T, 3) action indices (pan, tilt, vergence)."""
    rewards: np.ndarray
    """(T, 3) rewards: pan and tilt from the magno loss, vergence from the parvo loss."""
    errors: np.ndarray
    """(T + 1, 3) ground-truth errors (pan, tilt, vergence) at each iteration, for monitoring."""
    losses: dict[str, float] = field(default_factory=dict)
    """Mean reconstruction loss over the episode's states, per pathway."""
    seconds: dict[str, float] = field(default_factory=dict)
    """Where the episode's time went: "sim" (simulator: joints, render, retina), "act"
    (the networks' looks and the rewards)."""
    limit_hits: int = 0
    """Iterations that ended with pan or tilt at its range limit."""
    crop: str = ""
    """The stimulus shown (image and turn, e.g. "coffee@90deg") and the worker's crop count."""
    texture: int = 0

    def summary(self) -> dict[str, float | str]:
        """Per-episode numbers for the logs (errors at the episode's end, under epsilon-greedy),
        and what a burst of the losses may follow: the largest retinal slip (pan or tilt
        speed error) and vergence error within the episode, joint-limit hits, the crop."""
        out: dict[str, float | str] = {f"errors/train_{j}": float(abs(self.errors[-1, i]))
                                       for i, j in enumerate(JOINTS)}
        out.update({"episode/max_slip": float(np.abs(self.errors[:, :2]).max()),
                    "episode/max_vergence_error": float(np.abs(self.errors[:, 2]).max()),
                    "episode/limit_hits": self.limit_hits, "episode/texture": self.texture,
                    "episode/crop": self.crop})
        out.update({f"rewards/{j}": float(self.rewards[:, i].mean()) for i, j in enumerate(JOINTS)})
        out.update({f"losses/episode_{k}": v for k, v in self.losses.items()})
        out.update({f"perf/{k}_s": v for k, v in self.seconds.items()})
        return out


def play_episode(env: BinocularHeadEnv, agent: Agent, rng: np.random.Generator, *, epsilon: float,
                 reward_kind: str, reward_scale: float, seed: int | None = None) -> Episode:
    clock = time.perf_counter
    t0 = clock()
    env.reset(seed=seed)
    magno = env.magno()
    t1 = clock()
    look = agent.look(magno)
    sim_s, act_s = t1 - t0, clock() - t1
    states, actions, rewards = [], [], []
    errors = [list(env.errors().values())]
    loss_sum = {"parvo": 0.0, "magno": 0.0}
    truncated = False
    limit, hits = env.head.pan_tilt_limit, 0
    while not truncated:
        action = choose(look.q, epsilon, rng)
        t0 = clock()
        _, _, _, truncated, info = env.step(action)
        t1 = clock()
        hits += abs(env.head.state.pan) >= limit or abs(env.head.state.tilt) >= limit
        after = agent.look(env.magno())
        sim_s, act_s = sim_s + t1 - t0, act_s + clock() - t1
        r_magno = reward(reward_kind, reward_scale, look.loss["magno"], after.loss["magno"])
        r_parvo = reward(reward_kind, reward_scale, look.loss["parvo"], after.loss["parvo"])
        states.append(magno)
        actions.append(action)
        rewards.append((r_magno, r_magno, r_parvo))
        errors.append(list(info["errors"].values()))
        for k in loss_sum:
            loss_sum[k] += look.loss[k]
        magno, look = env.magno(), after
    n = len(actions)
    return Episode(magno=np.stack(states), actions=np.array(actions, dtype=np.int64),
                   rewards=np.array(rewards, dtype=np.float32), errors=np.array(errors),
                   losses={k: v / n for k, v in loss_sum.items()}, seconds={"sim": sim_s, "act": act_s},
                   limit_hits=int(hits), crop=env.stimulus_name, texture=env.textures_loaded)

"""Replay buffer (SPEC §7): the last N transitions, uniform batches, images as uint8."""

from __future__ import annotations

import numpy as np

from aec_dist.sim.retina import SIDE


class ReplayBuffer:
    """A transition is (magno stack of s_t, action, reward per joint). The magno stack
    (2 scales, [L_t-1, R_t-1, L_t, R_t]) holds the parvo input too, so nothing is stored
    twice: 24 KiB per transition."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.magno = np.zeros((capacity, 2, 12, SIDE, SIDE), np.uint8)
        self.actions = np.zeros((capacity, 3), np.int64)
        self.rewards = np.zeros((capacity, 3), np.float32)
        self.size = 0
        self._next = 0

    def __len__(self) -> int:
        return self.size

    def add(self, magno: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """Add transitions: magno (T, 2, 12, 32, 32), actions (T, 3), rewards (T, 3)."""
        for t in range(len(actions)):
            i = self._next
            self.magno[i], self.actions[i], self.rewards[i] = magno[t], actions[t], rewards[t]
            self._next = (i + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def contents(self) -> dict[str, np.ndarray]:
        """Copies of the stored transitions, oldest first (the arguments of `add`)."""
        order = (np.arange(self.size) + (self._next if self.size == self.capacity else 0)) % self.capacity
        return {"magno": self.magno[order], "actions": self.actions[order], "rewards": self.rewards[order]}

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        """Uniform over the stored transitions, with replacement: a batch is full from the
        first episode on, and once 1000 are stored about 9 % of a batch of 200 are repeats."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, self.size, size=batch_size)
        return {"magno": self.magno[idx], "actions": self.actions[idx], "rewards": self.rewards[idx]}

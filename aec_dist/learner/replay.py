"""Replay buffer (SPEC §7): the last N transitions, uniform batches, images as uint8."""

from __future__ import annotations

import numpy as np

from aec_dist.learner.networks import GRID
from aec_dist.learner.patches import PATCH_COLUMNS, pixel_patches
from aec_dist.sim.retina import SIDE


class ReplayBuffer:
    """A transition is (magno stack of s_t, action, reward per joint). The magno stack
    (2 scales, [L_t-1, R_t-1, L_t, R_t]) holds the parvo input too, so nothing is stored
    twice: 24 KiB per transition.

    With `patches` (a learner's buffer), each transition is also kept cut into the
    autoencoders' 8x8 patches (`update.pixel_patches`, 73.5 KiB more): a batch is then
    one gather, where cutting 200 stacks again costs ~15 ms per update. A mirror that
    only stores and returns transitions does without."""

    def __init__(self, capacity: int, patches: bool = False):
        self.capacity = capacity
        self.magno = np.zeros((capacity, 2, 12, SIDE, SIDE), np.uint8)
        self.actions = np.zeros((capacity, 3), np.int64)
        self.rewards = np.zeros((capacity, 3), np.float32)
        self.patches = None
        if patches:
            self.patches = np.zeros((2, capacity, GRID * GRID, PATCH_COLUMNS), np.uint8)
        self.size = 0
        self._next = 0

    def __len__(self) -> int:
        return self.size

    def add(self, magno: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """Add transitions: magno (T, 2, 12, 32, 32), actions (T, 3), rewards (T, 3)."""
        slots = (self._next + np.arange(len(actions))) % self.capacity
        self.magno[slots], self.actions[slots], self.rewards[slots] = magno, actions, rewards
        if self.patches is not None:
            self.patches[:, slots] = pixel_patches(magno).numpy()
        self._next = int(slots[-1] + 1) % self.capacity if len(slots) else self._next
        self.size = min(self.size + len(slots), self.capacity)

    def state(self) -> dict[str, np.ndarray]:
        """Copies of the stored transitions in their slots, and the next slot to write: with
        `load_state`, a buffer that draws the same batches from the same stream (a checkpoint's,
        a restarted worker's, the learner's mirror of a worker's buffer)."""
        n = self.size
        return {"magno": self.magno[:n].copy(), "actions": self.actions[:n].copy(), "rewards": self.rewards[:n].copy(),
                "next": np.array([self._next], np.int64)}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        """Hold exactly what `state` describes (ValueError for one that does not fit this buffer)."""
        n, nxt = len(state["actions"]), int(np.asarray(state["next"]).reshape(-1)[0])
        if (n > self.capacity or state["magno"].shape != (n, *self.magno.shape[1:]) or state["rewards"].shape != (n, 3)
                or state["actions"].shape != (n, 3) or not 0 <= nxt < max(self.capacity, 1)
                or (n < self.capacity and nxt != n)):
            raise ValueError(f"a replay state of {n} transitions does not fit a buffer of {self.capacity}")
        self.magno[:n], self.actions[:n], self.rewards[:n] = state["magno"], state["actions"], state["rewards"]
        if self.patches is not None and n:
            self.patches[:, :n] = pixel_patches(self.magno[:n]).numpy()
        self.size, self._next = n, nxt

    def sample(self, rng: np.random.Generator, batch_size: int) -> dict[str, np.ndarray]:
        """`batch_size` draws, uniform over the stored transitions, with replacement: a
        batch is full from the first episode on, and once 1000 are stored about 9 % of a
        batch of 200 are repeats. Each distinct transition drawn comes once, with `counts`
        (how often it was drawn; they sum to batch_size): the update weighs it by that."""
        return self.gather(*self.draw(rng, batch_size))

    def draw(self, rng: np.random.Generator, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """The draws of `sample`: distinct slots (sorted) and how often each was drawn. In
        learner mode the worker draws (from its own seeded stream) and the learner gathers
        the same slots from its mirror of the worker's buffer, which holds the same
        transitions in the same slots."""
        if self.size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return np.unique(rng.integers(0, self.size, size=batch_size), return_counts=True)

    def gather(self, idx: np.ndarray, counts: np.ndarray) -> dict[str, np.ndarray]:
        batch = {"magno": self.magno[idx], "actions": self.actions[idx], "rewards": self.rewards[idx],
                 "counts": counts}
        if self.patches is not None:
            batch["patches"] = self.patches[:, idx]
        return batch

"""Each worker's replay buffer as the parameter server mirrors it: a restarted worker gets its
experience back, and in learner mode the mirror is the learner's replay buffer for that
worker (kept with its patches cut, so a batch is one gather)."""

from __future__ import annotations

import numpy as np

from aec_dist.learner.replay import ReplayBuffer

TRANSITION_BYTES = 24 * 2**10
"""One transition's magno stack (2 x 12 x 32 x 32 uint8)."""
PATCH_BYTES = 2 * 49 * 768
"""The same cut into the autoencoders' patches (learner mode): 73.5 KiB more."""


def mirror_bytes(buffer_size: int, learner: bool) -> int:
    """What one worker's mirror holds when full (learner mode: ~98 MB for 1 000 transitions)."""
    return buffer_size * (TRANSITION_BYTES + (PATCH_BYTES if learner else 0))


class Mirrors:
    def __init__(self, capacity: int, patches: bool):
        self.capacity, self.patches = capacity, patches
        self._buffers: dict[int, ReplayBuffer] = {}

    def add(self, worker: int, magno: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        if worker not in self._buffers:
            self._buffers[worker] = ReplayBuffer(self.capacity, patches=self.patches)
        self._buffers[worker].add(magno, actions, rewards)

    def restore(self, worker: int, state: dict[str, np.ndarray]) -> None:
        """A worker's whole buffer again, slot for slot (ReplayBuffer.state(): the worker's own
        after this server restarted, or a checkpoint's), so that it and its mirror draw alike."""
        buffer = ReplayBuffer(self.capacity, patches=self.patches)
        buffer.load_state(state)
        self._buffers[worker] = buffer

    def state(self, worker: int) -> dict[str, np.ndarray] | None:
        buffer = self._buffers.get(worker)
        return buffer.state() if buffer is not None else None

    def states(self) -> dict[int, dict[str, np.ndarray]]:
        """Every mirror's state (copies): what a checkpoint keeps."""
        return {worker: buffer.state() for worker, buffer in sorted(self._buffers.items())}

    def size(self, worker: int) -> int:
        buffer = self._buffers.get(worker)
        return len(buffer) if buffer is not None else 0

    def drop(self, worker: int) -> None:
        self._buffers.pop(worker, None)

    def gather(self, worker: int, draw, batch_size: int) -> dict[str, np.ndarray] | None:
        """Learner mode: the batch a worker drew (ReplayBuffer.draw's distinct slots and
        counts), from its mirror; None if it is not a valid draw (slots outside the buffer,
        counts not summing to the batch size)."""
        buffer = self._buffers.get(worker)
        try:
            slots, counts = (np.asarray(a) for a in draw)
        except (TypeError, ValueError):
            return None
        if (buffer is None or slots.ndim != 1 or slots.shape != counts.shape or slots.dtype.kind not in "iu"
                or counts.dtype.kind not in "iu" or not len(slots) or slots.min() < 0 or slots.max() >= len(buffer)
                or int(counts.sum()) != batch_size or counts.min() < 1):
            return None
        return buffer.gather(slots, counts)

"""The run's mode (--mode, --shards) as one object, both sides of the wire: what a worker's push
carries, what the parameter server builds and keeps, what it reserves, whether a push can be
stale, and the banner's words. `mode_of` is the one reader of `config.mode` and
`config.shards` (Config's own checks aside): a new mode (a GPU learner group, an off-policy
correction) is a new Mode here, not a change at every place that asks "which mode?".

- gradients: each worker computes its gradient and pushes it; the server applies Adam (the paper's scheme);
- sharded gradients (--shards K): the same, the weights and Adam split over K shard actors;
- learner: workers push episodes (and the batch they drew); the server computes every update.
"""

from __future__ import annotations

from dataclasses import dataclass

from aec_dist.config import Config


@dataclass(frozen=True)
class Mode:
    name: str
    """"gradients" or "learner" (--mode)."""
    shards: int = 1
    """Weight shards (1: the server holds the weights and Adam itself)."""

    # --- a worker ---
    @property
    def worker_computes_gradients(self) -> bool:
        """A push carries a gradient (else the episode's batch draw: the learner computes it)."""
        return self.name == "gradients"

    @property
    def worker_buffer_patches(self) -> bool:
        """A worker's replay buffer keeps its transitions cut into patches (the update reads them
        there; a learner-mode worker only draws batches)."""
        return self.worker_computes_gradients

    # --- the parameter server ---
    @property
    def learner(self) -> bool:
        """The server computes the updates (learner mode)."""
        return self.name == "learner"

    @property
    def mirror_patches(self) -> bool:
        """The server's mirror of a worker's buffer is the learner's replay: kept with patches."""
        return self.learner

    @property
    def mirror_on_apply(self) -> bool:
        """A push's episode enters the mirror when it is applied (learner mode: when admitted,
        since the learner's batch is gathered from the mirror)."""
        return not self.learner

    @property
    def can_be_stale(self) -> bool:
        """A push is judged by its staleness (learner mode: every update is computed on the
        newest weights, never stale)."""
        return not self.learner

    def server_threads(self, config: Config) -> int:
        """Torch threads of the server: the learner computes updates with the workers' count;
        applying Adam needs one."""
        return config.torch_threads if self.learner else 1

    def server_cpus(self, config: Config) -> int:
        """CPUs the server reserves (applying Adam: none, a few ms per update)."""
        return config.torch_threads if self.learner else 0

    def server_gpus(self, config: Config) -> int:
        """The GPU the learner reserves: one with learner_device cuda (resolved from auto by the
        launcher where its node has one)."""
        return 1 if self.learner and config.learner_device == "cuda" else 0

    def words(self, config: Config) -> str:
        """The run banner's account of where updates happen."""
        if self.learner:
            return (f"learner mode: the parameter server computes every update on {config.torch_threads} CPU(s)"
                    + (" and a GPU" if config.learner_device == "cuda" else ""))
        return "workers compute gradients" + (f"; weights and Adam in {self.shards} shards" if self.shards > 1 else "")


def mode_of(config: Config) -> Mode:
    """The run's Mode: the one place --mode and --shards are read."""
    return Mode(config.mode, config.shards)

"""The parameter server as a Ray actor: its name, how it is placed and made, and whether Ray
restarted it (a restarted server reloads its own checkpoint)."""

from __future__ import annotations

import warnings

import ray

from aec_dist.config import Config
from aec_dist.param_server.modes import mode_of


def actor_name(run_id: str) -> str:
    return f"aec-param-server-{run_id}"


def restarted_by_ray() -> bool:
    """Whether Ray restarted this actor (False outside an actor, as in unit tests)."""
    context = ray.get_runtime_context() if ray.is_initialized() else None
    if not (context and context.get_actor_id()):
        return False
    with warnings.catch_warnings():  # Ray's property reads its own deprecated `actor_id` (Ray 2.61)
        warnings.simplefilter("ignore")
        return bool(context.was_current_actor_reconstructed)


def create(config: Config, run_id: str, resume: str, node_id: str, background_writes: bool = True,
           publish_interval_s: float | None = None, bundle: tuple | None = None):
    """The named, restartable actor, pinned to the launcher's node (where the run
    directory is), with no CPU reserved in gradients mode (applying Adam is a few ms per
    update) and `torch_threads` CPUs in learner mode (it computes every update).
    The pin is hard: Ray ignores a soft affinity for an actor that asks for no resources
    and picks a random node (ray-project/ray#25360); if the launcher's node dies, the
    launcher dies with it anyway. bundle=(placement group, index): the learner's CPUs are
    that bundle of a reservation made by the caller (a sweep's trial) instead."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy, PlacementGroupSchedulingStrategy

    from aec_dist.param_server.server import ParameterServer

    actor_class = ray.remote(concurrency_groups={"grad": 1, "control": 4})(ParameterServer)
    where = (PlacementGroupSchedulingStrategy(bundle[0], placement_group_bundle_index=bundle[1]) if bundle
             else NodeAffinitySchedulingStrategy(node_id=node_id, soft=False))
    return actor_class.options(
        name=actor_name(run_id), num_cpus=mode_of(config).server_cpus(config),
        num_gpus=mode_of(config).server_gpus(config),
        max_restarts=-1, max_task_retries=-1,
        scheduling_strategy=where,
    ).remote(config, run_id, resume, background_writes, publish_interval_s)

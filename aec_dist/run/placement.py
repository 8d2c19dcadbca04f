"""Whether the cluster can hold a run, before its actors are made: the workers' CPUs, the
memory the parameter server's mirrors take, the learner's device; and LaunchError, the one
way a launch says it cannot start."""

from __future__ import annotations

import os

from aec_dist.config import Config, ConfigError, worker_cpus
from aec_dist.param_server.mirrors import mirror_bytes
from aec_dist.param_server.modes import mode_of


def node_resource(node_id: str, name: str) -> float:
    """A node's total of one Ray resource (0 if it has none, or the node is gone)."""
    import ray

    return next((n["Resources"].get(name, 0) for n in ray.nodes() if n["NodeID"] == node_id), 0)


class LaunchError(RuntimeError):
    """The run cannot start: the message says why and what to do."""


def check_capacity(cfg: Config, cpus: float) -> None:
    """LaunchError if the cluster's CPUs cannot hold the workers (and the learner) now and the
    run does not wait for nodes to join (--wait-for-nodes)."""
    learner = mode_of(cfg).server_cpus(cfg)
    each = worker_cpus(cfg.cpus_per_worker)
    if cpus < cfg.workers * each + learner - 1e-9 and not cfg.wait_for_nodes:
        raise LaunchError(f"cannot place {cfg.workers} workers" + (f" and a {learner}-CPU learner" if learner else "")
                          + f": the cluster has {cpus:g} CPUs and each worker needs {each:g} (start more nodes, "
                          f"use --workers {max(1, int((cpus - learner) / each))}, share cores with "
                          f"--cpus-per-worker, or on an autoscaling cluster --wait-for-nodes)")


def check_memory(config: Config, workers: int, available_bytes: float) -> None:
    """The parameter server mirrors every worker's replay buffer (learner mode: with its patches,
    ~98 MB per worker at 1 000 transitions; gradients mode ~25 MB) and copies them into each
    checkpoint's snapshot: refuse a count whose mirrors and that copy would take more than half
    the server's node's free memory (a run that would be OOM-killed hours in, then at every restart)."""
    mode = mode_of(config)
    mirrors = workers * mirror_bytes(config.buffer_size, learner=mode.mirror_patches)
    need = mirrors + workers * mirror_bytes(config.buffer_size, learner=False)  # + the snapshot's copy
    if need > available_bytes / 2:
        raise ConfigError(f"--workers {workers} with --buffer-size {config.buffer_size} keeps {need / 2**30:.1f} GiB "
                          f"of replay buffers (mirrors and their checkpoint copy) on the parameter server's node, more "
                          f"than half of its {available_bytes / 2**30:.1f} GiB free memory: use fewer workers or a "
                          "smaller --buffer-size" + (", or --mode gradients" if mode.learner else ""))


def free_memory() -> float:
    """This node's memory available now (MemAvailable; the parameter server runs on the launcher's node)."""
    try:
        for line in open("/proc/meminfo"):
            if line.startswith("MemAvailable:"):
                return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def with_learner_device(config: Config, node_gpus: float | None = None) -> Config:
    """Learner mode's device, resolved: the learner runs on the launcher's node (where the
    run directory is), so "auto" is cuda where this node has a GPU and this torch sees
    CUDA, else cpu; "cuda" on a node without either is refused. node_gpus: this node's
    GPUs (default: Ray's count for it)."""
    if not mode_of(config).learner or config.learner_device == "cpu":
        return config
    import torch

    if node_gpus is None:
        import ray

        node = ray.get_runtime_context().get_node_id()
        node_gpus = node_resource(node, "GPU")
    cuda = torch.cuda.is_available()
    if config.learner_device == "cuda" and not (node_gpus >= 1 and cuda):
        raise LaunchError("--learner-device cuda: " + (
            "this node has no GPU in Ray (the learner runs on the launcher's node: launch from a GPU node)"
            if node_gpus < 1 else f"torch {torch.__version__} sees no CUDA device (a CPU-only build?)"))
    return config.replace(learner_device="cuda" if node_gpus >= 1 and cuda else "cpu")

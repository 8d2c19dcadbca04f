"""A simulator worker driven directly, in this process, against a real parameter-server
actor on a local Ray: it plays, pushes, takes the newest weights by version, and its
replay buffer is mirrored by the server."""

import numpy as np
import pytest
import ray

from aec_dist.actors.worker import SimulatorWorker
from aec_dist.config import Config
from aec_dist.param_server import actor as ps_actor


@pytest.fixture(scope="module")
def local_ray():
    ray.init(address="local", num_cpus=1, namespace="aec_dist_test", logging_level="ERROR", include_dashboard=False)
    yield
    ray.shutdown()


def test_a_worker_plays_pushes_and_follows_the_servers_versions(local_ray, tmp_path):
    config = Config(run_dir=str(tmp_path / "run"), episodes=4, buffer_size=100, batch_size=10, tensorboard=False,
                    eval_stimuli=1, eval_large_stimuli=1)
    server = ps_actor.create(config, "worker-test", "", ray.get_runtime_context().get_node_id())
    try:
        worker = SimulatorWorker(config, 0, ps_actor.actor_name("worker-test"))
        assert worker.weights.tag.version == 0  # the newest weights at start
        assert worker.run() == 4  # until the server's reply says the budget is reached
        status = ray.get(server.status.remote())
        assert status.weight_version == status.updates_applied == 4 and status.workers[0].episodes == 4
        assert status.workers[0].state == "stopped"  # its last reply said stop: not lost when silent
        # the server mirrors its buffer (what a restarted worker gets back)
        mirror = ray.get(server.register.remote(0, "node", 1))["mirror"]
        own, n = worker.buffer.state(), len(mirror["actions"])
        # 4 episodes applied; a fifth may have been played while the fourth push was in flight
        assert len(own["actions"]) in (40, 50) and n in (40, 50)
        assert all(np.array_equal(mirror[k], own[k][:n]) for k in ("magno", "actions", "rewards"))
        # it holds the weights it fetched last (before its last push was applied, or after)
        held = worker.weights.tag.version
        tag, ref = ray.get(server.latest.remote())
        assert held in (3, 4) and tag.version == 4
        assert worker.weights.update(tag, ref) == ("held" if held == 4 else "adopted")
        assert worker.weights.tag.version == 4 and worker.weights.update(tag, ref) == "held"
    finally:
        ray.kill(server, no_restart=True)

import pytest
import ray


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray of this module's own (each module passes alone)."""
    ray.init(address="local", num_cpus=2, namespace="aec_dist_test", logging_level="ERROR",
             include_dashboard=False)
    yield
    ray.shutdown()

"""Tests on a real Ray (local clusters, launches, gRPC): all marked `ray`, with a bystander
cluster beside them. The unit tests (tests/unit) start no Ray: `pytest tests/unit` is the
inner loop of whoever edits the networks, the update or the simulator."""

import pytest


def pytest_collection_modifyitems(config, items):
    for item in items:
        if "integration" in item.path.parts:
            item.add_marker(pytest.mark.ray)


@pytest.fixture(scope="session", autouse=True)
def bystander_cluster():
    """Another Ray cluster on this machine (a user's, say), on its own ports and temp dir,
    up from the first of these tests to the end of the session: every test must leave it alone
    (stop only what it started); its GCS and raylet are checked alive at the end.
    AEC_TEST_NO_BYSTANDER=1 skips it."""
    import os

    if os.environ.get("AEC_TEST_NO_BYSTANDER"):
        yield None
        return
    from tests.ray_helpers import Cluster, _processes, node_processes, ray_cli

    cluster = Cluster(num_cpus=0)
    commands = _processes()
    pids = [p for p in node_processes(cluster.tmp) if any(d in commands[p][1] for d in ("raylet", "gcs_server"))]
    assert len(pids) >= 2, "the bystander cluster's raylet and GCS were not found"
    yield cluster
    try:
        alive = ray_cli("status", "--address", cluster.address, timeout=60)
        gone = [p for p in pids if not os.path.exists(f"/proc/{p}")]
        assert alive.returncode == 0 and not gone, (
            f"the bystander Ray cluster was stopped by a test ({len(gone)} of its processes are gone):\n"
            f"{alive.stdout}\n{alive.stderr}")
    finally:
        cluster.stop()

"""Tests on a real Ray (local clusters, launches, gRPC): all marked `ray`, with a bystander
cluster beside them. The unit tests (tests/unit) start no Ray: `pytest tests/unit` is the
inner loop of whoever edits the networks, the update or the simulator."""

import pytest


@pytest.hookimpl(trylast=True)  # after any reordering plugin (pytest-randomly)
def pytest_collection_modifyitems(config, items):
    """A test marked `last` ends its module's shared run: it goes after the module's others
    on the same run (the same parameters: [gradients] after the other [gradients] tests, so
    the run is not started again for it), whatever order they run in. (tests/conftest.py
    marks these tests `ray`.)"""
    last = [i for i in items if i.get_closest_marker("last")]
    for item in last:
        items.remove(item)
    for item in last:
        mine = _params(item)
        module = [k for k, other in enumerate(items) if other.path == item.path]
        same = [k for k in module if all(_params(items[k]).get(name) == v for name, v in mine.items())]
        items.insert(max(same or module, default=len(items) - 1) + 1, item)


def _params(item) -> dict:
    spec = getattr(item, "callspec", None)
    return spec.params if spec else {}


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


@pytest.fixture(scope="module")
def cluster():
    """One Ray for a module's launches that need no embedded Ray of their own (starting one
    is ~9 s of a tiny launch on 2 cores). Modules that need another shape (more CPUs, the
    dashboard, this process attached as a driver) define their own `cluster`."""
    from tests.ray_helpers import Cluster

    c = Cluster(num_cpus=2)
    try:
        yield c
    finally:
        c.stop()


@pytest.fixture
def status_stub():
    """Connects a status client to a launch's gRPC address; its channel is closed when the
    test ends (left open, it would outlive the test until garbage collection, reconnecting to
    a server that has gone)."""
    import grpc

    from aec_dist.v1 import status_pb2_grpc as pb_grpc

    channels = []

    def connect(address: str):
        channels.append(grpc.insecure_channel(address))
        return pb_grpc.StatusServiceStub(channels[-1])

    yield connect
    for channel in channels:
        channel.close()

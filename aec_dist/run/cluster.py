"""Joining a Ray cluster (or starting an embedded one), and the gRPC environment every
command line sets up before it imports grpc (explicitly, by `quiet_grpc`)."""

from __future__ import annotations

import os
import socket
from typing import Any

from aec_dist.learner.precision import NATIVE_BF16_ENV
from aec_dist.run.placement import LaunchError

NAMESPACE = "aec_dist"
"""Ray namespace of every run's named actors (so other drivers and tools can find them)."""


def quiet_grpc() -> None:
    """gRPC's C core logs an INFO line whenever Ray forks while a gRPC thread runs ("Other
    threads are currently calling into gRPC, skipping fork() handlers"): errors only, and no
    fork handlers (a launch never uses gRPC in a child). Call before grpc is first imported."""
    os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
    os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")


def connect(address: str) -> tuple[str, str]:
    """Join the cluster at `address`, or a running local one, or start an embedded one.
    Returns (what happened, dashboard URL or "")."""
    import ray
    from ray.exceptions import AuthenticationError

    options: dict[str, Any] = {"namespace": NAMESPACE, "logging_level": "WARNING"}
    if (forced := os.environ.get(NATIVE_BF16_ENV)) is not None:  # the run's every process, on every node
        options["runtime_env"] = {"env_vars": {NATIVE_BF16_ENV: forced}}
    reachable(address)
    try:
        if address == "local":
            ctx = ray.init(address="local", **options)
            how = "started an embedded local Ray (--address local)"
        elif address:
            ctx, how = ray.init(address=address, **options), f"joined the Ray cluster at {address}"
        else:
            try:
                ctx, how = ray.init(address="auto", **options), "joined the running Ray cluster"
            except ConnectionError:
                ctx = ray.init(address="local", **options)
                how = "started an embedded local Ray (no cluster was running)"
    except AuthenticationError as e:
        raise LaunchError(f"Ray refused the connection: {e}") from e
    except ConnectionError as e:
        raise LaunchError(f"cannot reach a Ray cluster at {address!r}: {e}") from e
    except Exception as e:  # noqa: BLE001 - ray.init raises plain Exceptions (e.g. a node start-up timeout)
        raise LaunchError(f"Ray did not start: {e}") from e
    return how, getattr(ctx, "dashboard_url", "") or ""


def reachable(address: str, timeout_s: float = 10.0) -> None:
    """A cluster address host:port that takes no TCP connection fails now (ray.init would
    retry for minutes): LaunchError. "", "auto", "local" and ray:// addresses are Ray's to try."""
    host, sep, port = address.rpartition(":")
    if not sep or "://" in address or not port.isdigit():
        return
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise LaunchError(f"cannot reach a Ray cluster at {address}: {e.strerror or e} (is `ray start --head` "
                          "running there, and the port open?)") from None

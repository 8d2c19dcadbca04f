"""One run from start to its end, the same for `aec_dist.launch` and a sweep's trial: the
status service, the launcher's actors, polling with progress and events until done or asked
to stop, the final checkpoint and tests, and the actors removed. Ray must be connected."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from aec_dist.config import Config
from aec_dist.learner.fused import resolve_update_impl
from aec_dist.learner.networks import make_network
from aec_dist.learner.precision import resolve_precision
from aec_dist.run.console import Console
from aec_dist.run.launcher import Launcher
from aec_dist.status_service import GrpcError, StatusServer
from aec_dist.tokens import TOKEN_FILE, is_loopback

POLL_S = 1.0
"""How often the launcher refreshes the status (and the gRPC service's view of it)."""


@dataclass
class Outcome:
    completed: bool
    """The episode budget was reached (else: stopped by a signal or StopRun)."""
    checkpoint: dict
    final_test: dict | None
    """The final large test (None if the run was stopped, or its final tests failed)."""
    first_episodes: int
    elapsed: float
    close_error: str = ""
    """Why the run's last log copy to --storage failed, if it did."""
    log_error: str = ""
    """Why the run's own log could not be written at its end (a full disk), if it could not."""


def serve_status(launcher: Launcher, config: Config, token: str) -> tuple[StatusServer, str]:
    """The gRPC status service of the run, started (GrpcError if the address is taken or its
    TLS files cannot be read), and the address it is bound to (the port chosen, for a port of 0)."""
    tls = None
    if config.grpc_tls_cert:
        try:
            tls = (Path(config.grpc_tls_cert).read_bytes(), Path(config.grpc_tls_key).read_bytes())
        except OSError as e:
            raise GrpcError(f"cannot read --grpc-tls-cert/--grpc-tls-key: {e}") from e
    server = StatusServer(launcher, config.grpc_address, token, read_token=config.grpc_read_token, tls=tls)
    server.start()
    return server, f"{grpc_host(config.grpc_address)}:{server.port}"


def grpc_host(address: str) -> str:
    """The host part of a host:port gRPC address (IPv6 hosts in brackets keep them)."""
    return address.rpartition(":")[0]


def plaintext_warning(config: Config) -> str:
    """A warning for a status service served in plaintext beyond this machine ("" if none)."""
    if config.grpc_tls_cert or is_loopback(config.grpc_address):
        return ""
    return (f"warning: the status service listens on {config.grpc_address} in plaintext: anyone who reaches it can "
            "read the run's status" + ("" if config.grpc_read_token else " (--grpc-read-token keeps reads to token "
                                       "holders)") + " and see the token of every control call; serve it over TLS "
            "with --grpc-tls-cert/--grpc-tls-key")


class RunFailed(RuntimeError):
    """The run failed while it trained (an actor's error, a crash loop, the launch itself):
    `what` says so for the user, `checkpoint` is what the emergency save wrote (None if the
    parameter server did not answer)."""

    def __init__(self, what: str, checkpoint: dict | None):
        super().__init__(what)
        self.what, self.checkpoint = what, checkpoint


def train(launcher: Launcher, console: Console, on_status=None) -> Outcome:
    """Start the launcher's run, poll it until done or asked to stop (on_status sees each
    status), stop it (the final tests only if done), remove its actors. A failure ends with
    a checkpoint if the server still answers, and RunFailed."""
    import ray

    from aec_dist.run.placement import LaunchError
    from aec_dist.run.state import CrashLoop

    config, run = launcher.config, launcher.run
    start = time.time()
    try:
        launcher.start()
        run.set(state="running")
        status = run.status
        console.run_line(launcher.run_id, launcher.config, status, resolve_precision(config.precision),
                         resolve_update_impl(config.update_impl, make_network(config.network)),
                         ray.cluster_resources().get("CPU", 0))
        first = status.episodes
        while not run.stop_reason and not launcher.finished():
            status = launcher.poll()
            console.events(launcher.events)
            console.progress(status, config.log_every, time.time() - start, first)
            if on_status is not None:
                on_status(status)
            time.sleep(POLL_S)
        completed = launcher.finished()
        run.set(state="stopping")
        ckpt = launcher.stop(evaluate=completed)
        run.set(state="done" if completed else "stopped")
        outcome = Outcome(completed, ckpt, run.final_test, first, time.time() - start,
                          log_error=run.status.writer_error)
    except (LaunchError, CrashLoop, ray.exceptions.RayError, TimeoutError) as e:
        # one path for every way a run can fail: say what happened, keep what can be kept
        what = {LaunchError: "", CrashLoop: "the run is failing: "}.get(type(e), "an actor of the run failed: ")
        run.set(state="failed", error=f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
        ckpt = launcher.emergency_checkpoint()
        launcher.shutdown()
        console.events(launcher.events)
        raise RunFailed(f"{what}{e}", ckpt) from e
    except BaseException:
        launcher.shutdown()
        raise
    outcome.close_error = launcher.shutdown()
    console.events(launcher.events)
    return outcome


def token_path(config: Config) -> Path:
    return Path(config.run_dir) / TOKEN_FILE


def closing_code(outcome: Outcome, console: Console) -> int:
    """1 for a run whose final checkpoint, last storage copy or log failed (said on stderr), else 0."""
    code = 0
    if outcome.checkpoint.get("error"):
        console.error(f"the final checkpoint failed ({outcome.checkpoint['error']}); the one above is the last saved")
        code = 1
    if outcome.close_error:
        console.error(f"the last copy to --storage failed: {outcome.close_error}")
        code = 1
    if outcome.log_error:
        console.error(f"the run's log could not be written: {outcome.log_error}")
        code = 1
    return code


def run_summary(launcher: Launcher, outcome: Outcome, console: Console) -> Any:
    console.summary(launcher.config, launcher.run.status, outcome.final_test, outcome.checkpoint, outcome.completed,
                    launcher.run.stop_reason, outcome.elapsed, outcome.first_episodes)

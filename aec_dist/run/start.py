"""The launch from its parsed flags: the run's definition, the checks before anything
starts, then Ray, the status service and the run (aec_dist.launch parses; importing this
module imports torch, Ray and grpc, ~2 s, which `--help` and a mistyped flag need not wait for)."""

from __future__ import annotations

from aec_dist.run.cluster import quiet_grpc

quiet_grpc()  # before anything below imports grpc

import argparse
import os
import shutil
import signal
from pathlib import Path

from aec_dist.config import Config, ConfigError
from aec_dist.flags import typed_values
from aec_dist.learner import checkpoint
from aec_dist.learner.precision import PrecisionError, resolve_precision
from aec_dist.param_server.modes import mode_of
from aec_dist.param_server.policy import staleness_warning
from aec_dist.run import resume
from aec_dist.run.cluster import connect
from aec_dist.run.console import Console
from aec_dist.run.driver import (
    RunFailed,
    closing_code,
    plaintext_warning,
    run_summary,
    serve_status,
    token_path,
    train,
)
from aec_dist.run.inputs import (
    RunDirLock,
    absolute_paths,
    check_inputs,
    read_token,
    reads_need_the_token_beyond_loopback,
)
from aec_dist.run.launcher import Launcher
from aec_dist.run.placement import LaunchError, check_capacity
from aec_dist.run.resume import Continuation
from aec_dist.sim.stimuli import StimulusError
from aec_dist.status_service import GrpcError
from aec_dist.storage import RunStorage, StorageError
from aec_dist.tokens import TokenError, write_token


def start(args: argparse.Namespace, command: str) -> int:
    """A launch from its parsed flags (aec_dist.launch): the run's definition (the flags, a
    config file, or a continued run's record), the checks before anything starts, then the
    run; the exit status (0 done, 1 failed, 2 bad input)."""
    console = Console()
    continuation = None
    try:
        typed = typed_values(args)
        if typed.get("resume"):
            continuation = resume.plan(typed, args.override)
            continuation.command = command
            config = continuation.config
        elif args.override:
            raise ConfigError("--override changes a continued run's definition: it goes with --resume")
        else:
            config = Config.from_dict(typed, source=args.config or "flags")
        config = reads_need_the_token_beyond_loopback(config, typed)
        check_inputs(config, continuation)  # before absolute_paths, so errors name the paths as the user typed them
        token = read_token(config)
        lock = RunDirLock(config.run_dir)
    except (StimulusError, checkpoint.CheckpointError, LaunchError, StorageError, ConfigError, PrecisionError,
            resume.ResumeError, TokenError) as e:
        if continuation is not None:
            continuation.discard()
        console.error(str(e))
        return 2
    if continuation is not None:
        for note in continuation.notes(resolve_precision(config.precision)):
            console.line(note)
    if continuation is not None and continuation.fetched is not None:  # the run directory is ours now
        try:
            fetched = RunStorage(config.resume).download_run(Path(config.run_dir), skip=(checkpoint.FILE_NAME,))
            shutil.move(str(continuation.fetched), Path(config.run_dir) / checkpoint.FILE_NAME)
        except Exception as e:  # noqa: BLE001 - any of pyarrow's errors
            console.error(f"cannot resume from {config.resume}: {e}")
            continuation.discard()
            lock.release()
            return 2
        console.line(f"fetched {', '.join([checkpoint.FILE_NAME, *fetched])} from {config.resume}")
        config = config.replace(resume=config.run_dir)
    try:
        return _run(absolute_paths(config), console, token, continuation, command)
    finally:
        if continuation is not None:
            continuation.discard()
        lock.release()


def _run(config: Config, console: Console, token: str, continuation: Continuation | None = None,
         command: str = "") -> int:
    launcher = Launcher(config, continuation=continuation, command=command)
    stop_signals: list[int] = []

    def on_signal(signum, frame):
        if stop_signals:  # a second signal: no more waiting
            os._exit(130)
        stop_signals.append(signum)
        launcher.request_stop(signal.Signals(signum).name)

    # From the start: a Ctrl-C while Ray starts (seconds) stops the run once it is up.
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    # Before anything is written: the token (in memory), the status service (a taken port), Ray
    # (an unreachable cluster) and the cluster's CPUs; then the token file, then the run.
    try:
        grpc_server, grpc_address = serve_status(launcher, config, token)
    except GrpcError as e:
        console.error(f"{e} (choose another --grpc-address)")
        return 2
    console.quiet_ray_about_the_run()
    try:
        how, dashboard = connect(config.address)
    except LaunchError as e:
        console.error(str(e))
        grpc_server.stop()
        return 2
    import ray

    try:
        check_capacity(config, ray.cluster_resources().get("CPU", 0))
        write_token(config.run_dir, token)
    except (LaunchError, OSError) as e:
        console.error(f"{how}, but {e}" if isinstance(e, LaunchError) else f"cannot write the run's token to "
                      f"{e.filename}: {e.strerror} (check --run-dir)")
        grpc_server.stop()
        ray.shutdown()
        return 2
    try:
        console.started(how, ray.cluster_resources().get("CPU", 0), grpc_address, token_path(config), dashboard)
        for warning in (staleness_warning(config.max_staleness, config.workers, mode_of(config)), plaintext_warning(config)):
            if warning:
                console.line(warning)
        outcome = train(launcher, console)
        run_summary(launcher, outcome, console)
        return closing_code(outcome, console)
    except RunFailed as e:
        console.failed(e.what, e.checkpoint, config.run_dir)
        return 1
    finally:
        grpc_server.stop()
        ray.shutdown()

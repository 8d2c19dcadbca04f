"""Launch a distributed, asynchronous training run (SPEC §8).

    python -m aec_dist.launch --workers N [--episodes E] [--reward new|old]
                              [--run-dir DIR] [--resume CKPT] [--address ADDR] ...

Joins a running Ray cluster (`ray start --head` on this machine, or --address) and,
when none runs, starts an embedded local Ray. Creates the parameter server, N simulator
workers (spread over the cluster's nodes) and the evaluators; prints progress; stops
after E episodes with a final evaluation and checkpoint (E = 0: until stopped).
SIGINT/SIGTERM: final checkpoint, then a clean exit. Every flag is a field of
aec_dist.config.Config (see --help).
"""

from __future__ import annotations

import os

# gRPC's C core logs an INFO line whenever Ray forks while a gRPC thread runs ("Other
# threads are currently calling into gRPC, skipping fork() handlers"): errors only, and
# no fork handlers (the launcher never uses gRPC in a child). Set before grpc is imported.
os.environ.setdefault("GRPC_VERBOSITY", "ERROR")
os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "false")

import fcntl
import shlex
import shutil
import signal
import socket
import sys
from pathlib import Path
from typing import Any

from aec_dist.config import Config, ConfigError, build_parser, typed_values
from aec_dist.learner import checkpoint
from aec_dist.learner.precision import NATIVE_BF16_ENV, PrecisionError, resolve_precision
from aec_dist.param_server.policy import check_staleness_bound, staleness_warning
from aec_dist.run import resume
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
from aec_dist.run.launcher import Launcher, LaunchError, check_capacity, with_learner_device  # noqa: F401 - the CLI's names
from aec_dist.run.resume import PATH_FIELDS, Continuation, absolute
from aec_dist.sim.perturb import PerturbationError, Schedule
from aec_dist.sim.stimuli import StimulusError, StimulusSet
from aec_dist.status_service import GrpcError, TokenError, choose_token, is_loopback, write_token
from aec_dist.storage import RunStorage, StorageError, check_uri, is_uri, local_path

NAMESPACE = "aec_dist"
"""Ray namespace of every run's named actors (so other drivers and tools can find them)."""
def _overlaps(a: Path, b: Path) -> bool:
    a, b = a.resolve(), b.resolve()
    return a == b or a in b.parents or b in a.parents


def check_inputs(config: Config, continuation: Continuation | None = None) -> None:
    """Everything that can be checked before touching Ray, so bad input fails fast (and
    nothing is written: no run directory, no token, no storage). A continuation's checkpoint
    and run directory are checked already (resume.plan)."""
    StimulusSet(config.stimuli)  # raises StimulusError naming the bad file
    try:
        Schedule(config.perturb)
    except PerturbationError as e:
        raise ConfigError(f"perturb: {e}") from None
    resolve_precision(config.precision)  # raises PrecisionError for a bad AEC_NATIVE_BF16
    # (at launch, not in Config: an old checkpoint's config stays readable)
    check_staleness_bound(config.max_staleness, config.workers, config.mode)
    check_uri("storage", config.storage)
    check_uri("resume", config.resume)
    check_tls(config)
    if continuation is None and (Path(config.run_dir) / checkpoint.FILE_NAME).exists():
        raise LaunchError(f"{config.run_dir} already holds a checkpoint of an earlier run: continue it with "
                          f"--resume {config.run_dir}, or choose another --run-dir")
    if config.storage:
        folder = local_path(config.storage)
        if folder is not None and _overlaps(folder, Path(config.run_dir)):
            raise LaunchError(f"--storage {config.storage} overlaps --run-dir {config.run_dir}: the copies would "
                              "replace the run's live files; give a place outside the run directory")
        storage = RunStorage(config.storage)
        storage.check()  # raises StorageError
        owner = storage.owner()
        if owner and not _continues(config, continuation, owner):
            raise LaunchError(f"--storage {config.storage} holds another run's copy (run {owner}): continue that run "
                              f"with --resume {config.storage}, or choose another --storage")


def check_tls(config: Config) -> None:
    """The TLS files, read and checked as a key pair now (gRPC would only fail to bind later,
    saying nothing of the files): ConfigError naming the file and what is wrong with it."""
    if not config.grpc_tls_cert:
        return
    import ssl

    for flag, path in (("--grpc-tls-cert", config.grpc_tls_cert), ("--grpc-tls-key", config.grpc_tls_key)):
        try:
            Path(path).read_bytes()
        except OSError as e:
            raise ConfigError(f"{flag} {path}: {e.strerror}") from None
    try:
        ssl.create_default_context(ssl.Purpose.CLIENT_AUTH).load_cert_chain(config.grpc_tls_cert, config.grpc_tls_key)
    except ssl.SSLError as e:
        raise ConfigError(f"--grpc-tls-cert {config.grpc_tls_cert} / --grpc-tls-key {config.grpc_tls_key}: not a PEM "
                          f"certificate chain and its private key ({e.reason or e})") from None


def _continues(config: Config, continuation: Continuation | None, owner: str) -> bool:
    """Whether this launch continues the run that owns the storage (resuming it from there,
    or from a checkpoint it wrote)."""
    if continuation is None:
        return False
    if is_uri(config.resume):
        return config.resume.rstrip("/") == config.storage.rstrip("/")
    return continuation.checkpoint.run_id == owner


def absolute_paths(config: Config) -> Config:
    """Actors do not run in the launcher's working directory: give them absolute paths."""
    return config.replace(**{name: absolute(name, getattr(config, name)) for name in PATH_FIELDS})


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


class RunDirLock:
    """An exclusive lock on <run dir>/.launch.lock for the life of a launch, so that a
    second launch into a directory in use stops before it touches anything there (its
    token, logs, checkpoint). The OS drops the lock when the launcher dies, however."""

    def __init__(self, run_dir: str):
        self.path = Path(run_dir) / ".launch.lock"
        try:
            Path(run_dir).mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a+")  # noqa: SIM115 - held until release()
        except (FileExistsError, NotADirectoryError):
            raise LaunchError(f"--run-dir {run_dir} is not a folder (a file is in the way)") from None
        except OSError as e:
            raise LaunchError(f"--run-dir {run_dir} cannot be written: {e.strerror}") from None
        try:
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._file.seek(0)
            holder = self._file.read().strip() or "another process"
            self._file.close()
            raise LaunchError(f"{run_dir} is in use by a running launch ({holder}): stop it first, or choose "
                              f"another --run-dir") from None
        except OSError as e:  # ENOLCK: an NFS mount without a lock daemon
            self._file.close()
            raise LaunchError(f"--run-dir {run_dir} cannot be locked ({e.strerror}): its filesystem keeps no locks "
                              "(NFS without a lock daemon?); choose a folder on a local disk") from None
        self._file.truncate(0)
        self._file.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        self._file.flush()

    def release(self) -> None:
        self._file.close()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser("python -m aec_dist.launch", __doc__.strip().splitlines()[0])
    parser.add_argument("--override", action="append", default=[], metavar="FIELD=VALUE",
                        help="with --resume: change a field of the run's definition (recorded in run.json); "
                             "repeatable (docs/operations.md)")
    args = parser.parse_args(argv)
    command = "python -m aec_dist.launch " + shlex.join(sys.argv[1:] if argv is None else argv)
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


def reads_need_the_token_beyond_loopback(config: Config, typed: dict) -> Config:
    """--grpc-read-token is the default for a status service bound beyond this machine (reads
    stay open on loopback, where the README's commands use them); --no-grpc-read-token opens them."""
    if "grpc_read_token" in typed or config.grpc_read_token or is_loopback(config.grpc_address):
        return config
    return config.replace(grpc_read_token=True)


def read_token(config: Config) -> str:
    """The run's control token (choose_token), an unreadable --grpc-token-file a ConfigError."""
    try:
        return choose_token(config.grpc_token, config.grpc_token_file)
    except OSError as e:
        raise ConfigError(f"cannot read --grpc-token-file {config.grpc_token_file}: {e.strerror}") from None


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
        for warning in (staleness_warning(config.max_staleness, config.workers, config.mode), plaintext_warning(config)):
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


if __name__ == "__main__":
    sys.exit(main())

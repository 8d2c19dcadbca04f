"""What a launch checks before anything starts or is written (the inputs, the run directory,
the storage, the TLS files, the token), the run directory's lock, and the paths actors get:
one place for `aec_dist.launch` and `aec_dist.sweep`."""

from __future__ import annotations

import fcntl
import os
import socket
from pathlib import Path

from aec_dist.config import Config, ConfigError
from aec_dist.learner import checkpoint
from aec_dist.learner.precision import resolve_precision
from aec_dist.param_server.modes import mode_of
from aec_dist.param_server.policy import check_staleness_bound
from aec_dist.run.placement import LaunchError
from aec_dist.run.resume import PATH_FIELDS, Continuation, absolute
from aec_dist.sim.perturb import PerturbationError, Schedule
from aec_dist.sim.stimuli import StimulusSet
from aec_dist.storage import RunStorage, check_uri, is_uri, local_path
from aec_dist.tokens import choose_token, is_loopback


def _overlaps(a: Path, b: Path) -> bool:
    a, b = a.resolve(), b.resolve()
    return a == b or a in b.parents or b in a.parents


def check_inputs(config: Config, continuation: Continuation | None = None) -> None:
    """Everything that can be checked before touching Ray, so bad input fails fast (and
    nothing is written: no run directory, no token, no storage). A continuation's checkpoint
    and run directory are checked already (resume.plan)."""
    StimulusSet(config.stimuli)  # raises StimulusError naming the bad file
    from aec_dist.learner.networks import NETWORKS

    if config.network not in NETWORKS:
        raise ConfigError(f"network must be one of {', '.join(NETWORKS)} (learner/networks.py NETWORKS), got "
                          f"{config.network!r}")
    try:
        Schedule(config.perturb)
    except PerturbationError as e:
        raise ConfigError(f"perturb: {e}") from None
    resolve_precision(config.precision)  # raises PrecisionError for a bad AEC_NATIVE_BF16
    # (at launch, not in Config: an old checkpoint's config stays readable)
    check_staleness_bound(config.max_staleness, config.workers, mode_of(config))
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

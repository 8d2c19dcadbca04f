"""Who may call a run's status service: the control token (chosen, checked, written to the
run directory 0600) and what counts as this machine (loopback). No gRPC here: the input
checks read these before anything imports grpc."""

from __future__ import annotations

import os
import secrets
import tempfile
from pathlib import Path

TOKEN_FILE = "grpc_token"
TOKEN_ENV = "AEC_GRPC_TOKEN"
MIN_TOKEN_BYTES = 16
"""A token given (not generated: 32 random bytes) must be at least this long."""


class TokenError(ValueError):
    """A control token that is too short to keep anyone out."""


def choose_token(given: str = "", token_file: str = "") -> str:
    """The control token: from --grpc-token-file, else the AEC_GRPC_TOKEN environment
    variable, else --grpc-token, else a new one (OSError for an unreadable file, TokenError
    for a given one shorter than MIN_TOKEN_BYTES)."""
    chosen = (Path(token_file).read_text().strip() if token_file else "") or os.environ.get(TOKEN_ENV, "") or given
    if chosen and len(chosen.encode()) < MIN_TOKEN_BYTES:
        source = "--grpc-token-file" if token_file else TOKEN_ENV if os.environ.get(TOKEN_ENV) else "--grpc-token"
        raise TokenError(f"the control token of {source} has {len(chosen.encode())} bytes: give at least "
                         f"{MIN_TOKEN_BYTES} (or none: one is generated)")
    return chosen or secrets.token_urlsafe(32)


def write_token(run_dir: str, token: str) -> None:
    """Write the token to <run dir>/grpc_token with mode 0600 (where a user or script reads
    it); never into run.json, checkpoints or logs."""
    path = Path(run_dir) / TOKEN_FILE
    path.parent.mkdir(parents=True, exist_ok=True)
    # a new file, 0600 from its creation (mkstemp), moved over the old one: the token is never
    # written into a file that someone else can read, even for a moment
    fd, tmp = tempfile.mkstemp(prefix=f".{TOKEN_FILE}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def resolve_token(run_dir: str, given: str = "", token_file: str = "") -> str:
    """choose_token, written to the run directory (write_token)."""
    token = choose_token(given, token_file)
    write_token(run_dir, token)
    return token


def is_loopback(address: str) -> bool:
    """Whether a host:port (or host) stays on this machine."""
    host = address.rpartition(":")[0] if ":" in address and not address.endswith("]") else address
    return host.strip("[]") in ("127.0.0.1", "localhost", "::1") or host.startswith("127.")

"""run.json: a run's original definition and one record per continuation (when, the command
line, what it continued from, the overrides and the fields given anew, the CPU, the commit)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from aec_dist.config import Config

if TYPE_CHECKING:
    from aec_dist.run.resume import Continuation

RUN_FILE = "run.json"


def read_run_json(run_dir: str | Path) -> dict[str, Any]:
    path = Path(run_dir) / RUN_FILE
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except (OSError, ValueError):
        return {}


def run_ids(run: dict[str, Any]) -> set[str]:
    """Every run id of a run.json's lineage: the original's, and each continuation's and the one it continued."""
    ids = {run.get("run_id", "")}
    for c in run.get("continuations", []):
        ids |= {c.get("run_id", ""), c.get("continued_run", "")}
    return ids - {""}


def current_config(run: dict[str, Any]) -> dict[str, Any]:
    """The configuration a run.json's latest launch ran with (its definition and settings)."""
    continuations = run.get("continuations") or []
    return continuations[-1]["config"] if continuations else run.get("config", {})


def write_run_json(config: Config, run_id: str, continuation: Continuation | None, precision: str,
                   command: str = "") -> None:
    """A fresh run's run.json; or a continuation's record appended to the run's (copied from
    the directory it continues, when it continues into a new one)."""
    run_dir = Path(config.run_dir)
    record = {"run_id": run_id, "started": time.time(), "precision": precision, "cpu": _cpu(), "commit": commit(),
              "command": continuation.command if continuation is not None else command}
    if continuation is None:
        run = {**record, "config": config.persistable(), "continuations": []}
    else:
        ckpt = continuation.checkpoint
        run = continuation.lineage()
        if not run:  # (a checkpoint without its run.json: its stored config is the definition)
            run = {"run_id": ckpt.run_id, "config": ckpt.config.persistable(), "continuations": []}
        run.setdefault("continuations", []).append({
            **record, "continued_run": ckpt.run_id, "resumed_from": continuation.source, "version": ckpt.version,
            "episodes": ckpt.counters.get("episodes", 0), "overrides": continuation.overrides,
            "changed": continuation.changed, "legacy_filled": ckpt.filled, "config": config.persistable()})
    tmp = run_dir / f".{RUN_FILE}.part"
    tmp.write_text(json.dumps(run, indent=1) + "\n")
    os.replace(tmp, run_dir / RUN_FILE)


def _cpu() -> str:
    from aec_dist.hardware import cpu_model

    return cpu_model()


def commit() -> str:
    """The git commit of the code running (with "+changes" for a dirty tree), or "unknown"."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              timeout=10)
        if head.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return head.stdout.strip() + ("+changes" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"

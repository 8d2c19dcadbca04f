"""A continued run is the run it continues (`--resume`): its definition comes from the
checkpoint's stored config, the operational fields may be given anew, and a definition field
typed with another value is refused before anything starts or is written, unless it is
named in `--override FIELD=VALUE` (then recorded in run.json). The table of every field is
in docs/operations.md (`python -m aec_dist.run.resume` prints it).

run.json (aec_dist/run/record.py) keeps the run's original definition and one record per continuation: when, the
command line, what it continued from (path, run, version, episodes), the overrides and the
other fields given anew, the CPU, the commit.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aec_dist.config import OPERATIONAL, Config, ConfigError
from aec_dist.flags import parse_value
from aec_dist.learner import checkpoint
from aec_dist.redaction import REDACTED
from aec_dist.run.record import RUN_FILE, read_run_json, run_ids
from aec_dist.sim.stimuli import absolute_spec
from aec_dist.storage import CHECKPOINT, RunStorage, StorageError, check_uri, is_uri

PATH_FIELDS = ("run_dir", "resume", "stimuli", "storage", "grpc_token_file", "grpc_tls_cert", "grpc_tls_key")
"""Fields holding a path: compared (and stored) as absolute paths; URIs stay as they are."""


class ResumeError(ValueError):
    """A continuation refused: one line saying which field, both values and the way on."""


@dataclass
class Continuation:
    """What a `--resume` continues from and how."""

    config: Config
    """The continued run's configuration: the stored definition, the operational fields given anew."""
    checkpoint: checkpoint.Checkpoint
    source: str
    """The --resume as typed (a checkpoint file, a run directory, a storage URI)."""
    overrides: dict[str, Any] = field(default_factory=dict)
    """Definition fields changed with --override: {field: [stored, new]}."""
    changed: dict[str, Any] = field(default_factory=dict)
    """Operational fields given another value: {field: [stored, new]}."""
    fetched: Path | None = None
    """A storage URI's checkpoint, fetched into a temporary folder (moved into the run directory once it is ours)."""
    command: str = ""
    """The command line of the continuation, for its record in run.json."""

    def lineage(self) -> dict[str, Any]:
        """The run.json of the run continued (in place: the run directory's; else the folder or
        storage continued from): {} if there is none."""
        here = read_run_json(self.config.run_dir)
        if here:
            return here
        return read_run_json(self.fetched.parent if self.fetched is not None
                             else checkpoint.resolve(self.source).parent)

    def notes(self, precision: str) -> list[str]:
        """Lines for the console: the legacy fields filled, the overrides, arithmetic that
        differs from the run's (--precision auto on another CPU)."""
        lines = []
        before = self.lineage().get("precision")
        if before and before != precision:
            lines.append(f"note: --precision {self.config.precision} gives {precision} on this CPU, the run computed "
                         f"in {before} (recorded in run.json)")
        if self.checkpoint.filled:
            lines.append(f"note: {self.source} was written before {', '.join(self.checkpoint.filled)} existed: they "
                         "take the values that reproduce its behaviour then ("
                         + ", ".join(f"{n}={getattr(self.config, n)!r}" for n in self.checkpoint.filled) + ")")
        if self.overrides:
            lines.append("note: the continuation changes the run's definition (--override): " + ", ".join(
                f"{n} {old!r} -> {new!r}" for n, (old, new) in self.overrides.items()))
        return lines

    def discard(self) -> None:
        if self.fetched is not None:
            shutil.rmtree(self.fetched.parent, ignore_errors=True)


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def absolute(name: str, value: Any) -> Any:
    """A path field's value as an absolute path (actors do not run in the launcher's folder)."""
    if name == "stimuli":  # a source name stays one; a folder (or a mixture's) becomes absolute
        return absolute_spec(value)
    if name in PATH_FIELDS and isinstance(value, str) and value and not is_uri(value):
        return os.path.abspath(value)
    return value


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """["FIELD=VALUE", ...] -> {field: typed value}; each field a definition field."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip().lstrip("-").replace("-", "_")
        if not sep:
            raise ResumeError(f"--override takes FIELD=VALUE, got {item!r}")
        if name in OPERATIONAL:
            raise ResumeError(f"--override {name}: {flag(name)} may be given anew on a continuation as it is")
        try:
            out[name] = absolute(name, parse_value(name, text))
        except ConfigError as e:
            raise ResumeError(f"--override {e}") from None
    return out


def plan(typed: dict[str, Any], override_items: list[str]) -> Continuation:
    """The continuation a launch with these typed values (the flags and --config file) and
    --override items asks for, checked: ResumeError (or CheckpointError, StorageError) before
    anything is started or written."""
    source = str(typed["resume"])
    check_uri("resume", source)  # before anything is fetched (or echoed)
    overrides = parse_overrides(override_items)
    fetched = _fetch(source) if is_uri(source) else None
    try:
        ckpt = checkpoint.load(fetched or source)
        checkpoint.check_layout(ckpt.layout, _layout(ckpt.config.network), fetched or source)
        continuation = merge(ckpt, source, typed, overrides)
        continuation.fetched = fetched
        check_target(continuation)
    except BaseException:
        if fetched is not None:
            shutil.rmtree(fetched.parent, ignore_errors=True)
        raise
    return continuation


def merge(ckpt: checkpoint.Checkpoint, source: str, typed: dict[str, Any], overrides: dict[str, Any]) -> Continuation:
    """The stored config, the operational fields typed, the overrides; a definition field typed
    with another value than the stored one is refused."""
    stored = ckpt.config
    values = stored.to_dict()
    changed: dict[str, Any] = {}
    for name, value in typed.items():
        value, old = absolute(name, value), getattr(stored, name)
        if name in OPERATIONAL:
            if value != old and name not in ("resume", "run_dir"):
                changed[name] = [old, value]
            values[name] = value
        elif name in overrides:
            if value != overrides[name]:
                raise ResumeError(f"{flag(name)} {value!r} and --override {name}={overrides[name]!r} disagree")
        elif value != old:
            raise ResumeError(
                f"{flag(name)} {value!r} differs from the run's {old!r} ({source} continues the run it was written by): "
                f"change it with --override {name}={value} (recorded in the run), or start a new run")
    for name in ("storage",):  # a URI option persisted redacted (a secret): the stored value cannot be used
        if REDACTED in str(values[name]) and name not in typed:
            raise ResumeError(f"the run's --{name} was stored with options redacted ({values[name]}): give "
                              f"--{name} again, with them")
    overrides = {n: [getattr(stored, n), v] for n, v in overrides.items() if v != getattr(stored, n)}
    values.update({n: new for n, (_, new) in overrides.items()})
    values["resume"] = source if is_uri(source) else os.path.abspath(source)
    if "run_dir" not in typed:  # in place: where the checkpoint is (a URI's: the default run directory)
        values["run_dir"] = (os.path.abspath(Config().run_dir) if is_uri(source)
                             else str(checkpoint.resolve(source).parent.resolve()))
    try:
        config = Config.from_dict(values, source="the continued run's configuration")
    except ConfigError as e:
        raise ResumeError(str(e)) from None
    done = ckpt.counters.get("episodes", 0)
    if config.episodes and config.episodes <= done:
        raise ResumeError(f"{source} is at {done} episodes already, the run's budget is {config.episodes}: give "
                          f"--episodes N with N > {done} (or 0: until stopped)")
    return Continuation(config=config, checkpoint=ckpt, source=source, overrides=overrides, changed=changed)


def check_target(c: Continuation) -> None:
    """The run directory must hold nothing but this run: the checkpoint continued (in place),
    or a continuation of the same run that wrote no checkpoint yet, or nothing."""
    run_dir = Path(c.config.run_dir)
    own = run_dir / CHECKPOINT
    if c.fetched is not None:
        if own.exists():
            raise ResumeError(f"{run_dir} already holds a checkpoint: resuming from {c.source} would replace it; "
                              "choose another --run-dir")
        return
    if own.exists():
        if own.resolve() != checkpoint.resolve(c.source).resolve():
            raise ResumeError(f"{run_dir} holds another run's checkpoint: continuing {c.source} there would replace "
                              "it; choose another --run-dir")
        return
    lineage = run_ids(read_run_json(run_dir))
    if lineage and c.checkpoint.run_id not in lineage:
        raise ResumeError(f"{run_dir} holds another run's logs ({run_dir / RUN_FILE}): continuing {c.source} there "
                          "would mix them; choose another --run-dir")


def _fetch(uri: str) -> Path:
    """A storage URI's checkpoint (and run.json, the run's lineage), into a temporary folder
    outside the run directory."""
    folder = Path(tempfile.mkdtemp(prefix="aec_resume_"))
    try:
        storage = RunStorage(uri)
        if not storage.exists(CHECKPOINT):
            raise StorageError(f"--resume {uri} holds no {CHECKPOINT}")
        for name in (CHECKPOINT, RUN_FILE):
            if storage.exists(name):
                storage.download(name, folder / name)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder / CHECKPOINT


def _layout(network: str):
    from aec_dist.learner.networks import make_network

    try:
        return make_network(network).layout
    except ValueError as e:  # a network this code does not have
        raise ResumeError(f"the run's {e}") from None


def markdown() -> str:
    """docs/operations.md's table: every field, what a continuation does with it."""
    from aec_dist.flags import field_docs

    docs = field_docs()
    lines = ["| field | on `--resume` | meaning |", "|---|---|---|"]
    for f in dataclasses.fields(Config):
        if f.name in OPERATIONAL:
            what = {"episodes": "may change (must exceed the checkpoint's episodes; 0: until stopped)",
                    "run_dir": "may change (default: the folder of the checkpoint continued; another run's is refused)",
                    "resume": "the checkpoint continued"}.get(f.name, "may change")
        else:
            what = "restored; another value refused (exit 2) unless `--override`"
        lines.append(f"| `{f.name}` | {what} | {docs.get(f.name, '').replace('|', chr(92) + '|')} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(markdown(), end="")

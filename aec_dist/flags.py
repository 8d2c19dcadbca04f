"""The command-line flags of every entry point, generated from the Config dataclass (the
field's docstring is the flag's help, its section the flag's group), and
docs/configuration.md generated from the same (`python -m aec_dist.flags > docs/configuration.md`;
a test checks it is current)."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import textwrap
import typing
from typing import Any, Literal

from aec_dist.config import Config, ConfigError, read_file


def field_docs(cls: type = Config) -> dict[str, str]:
    """The one-line docstring under each field (attribute docstrings, read from source)."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs: dict[str, str] = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)):
            docs[node.target.id] = str(nxt.value.value).strip()
    return docs


def field_groups(cls: type = Config) -> dict[str, str]:
    """Each field's section, from the `# --- section ---` comments above it in the source."""
    groups, current = {}, "options"
    for line in inspect.getsource(cls).splitlines():
        if match := re.match(r"\s*# --- (.+?) ---", line):
            current = match.group(1)
        elif match := re.match(r"\s+(\w+): ", line):
            groups[match.group(1)] = current
    return groups


class ArgumentParser(argparse.ArgumentParser):
    """argparse, but a bad flag or value is one line (not the ~60-flag usage block) and exit 2."""

    def error(self, message: str):  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser(prog: str, description: str, fields: list[str] | None = None) -> argparse.ArgumentParser:
    """An argparse parser with one --flag per Config field (or per named field), in
    argument groups by the dataclass's sections (run, simulator, learning, ...)."""
    parser = ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", metavar="FILE", default=None,
                        help="JSON or TOML file of field values; flags given here override it")
    hints, docs, sections = typing.get_type_hints(Config), field_docs(), field_groups()
    groups: dict[str, argparse._ArgumentGroup] = {}
    for f in dataclasses.fields(Config):
        if fields is not None and f.name not in fields:
            continue
        section = sections.get(f.name, "options")
        if section not in groups:
            groups[section] = parser.add_argument_group(section)
        flag, hint = "--" + f.name.replace("_", "-"), hints[f.name]
        kwargs: dict[str, Any] = dict(dest=f.name, default=argparse.SUPPRESS,
                                      # argparse %-formats help: a docstring's "%" stays a "%"
                                      help=f"{docs.get(f.name, '')} (default: {f.default!r})".replace("%", "%%"))
        if hint is bool:
            kwargs["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(hint) is Literal:
            kwargs["choices"] = list(typing.get_args(hint))
        else:
            kwargs["type"] = hint
            kwargs["metavar"] = hint.__name__.upper()
        groups[section].add_argument(flag, **kwargs)
    return parser


def typed_values(args: argparse.Namespace) -> dict[str, Any]:
    """The field values the user gave: the --config file's, then the flags typed on top (the
    parser's defaults are SUPPRESS, so an untyped flag is absent). ConfigError for a bad file."""
    flags = {k: v for k, v in vars(args).items() if k in {f.name for f in dataclasses.fields(Config)}}
    return {**(read_file(args.config) if getattr(args, "config", None) else {}), **flags}


def config_from_args(args: argparse.Namespace, parser: argparse.ArgumentParser) -> Config:
    """File values, then flags on top; any bad value exits 2 with the parser's one-line error."""
    try:
        return Config.from_dict(typed_values(args), source=args.config or "flags")
    except ConfigError as e:
        parser.error(str(e))
        raise  # unreachable: parser.error exits


def parse_value(name: str, text: str) -> Any:
    """A field's value from its text on a command line (`--override FIELD=VALUE`, a sweep's
    --grid), checked by the field's own rules; ConfigError names the field."""
    hints = typing.get_type_hints(Config)
    if name not in hints:
        raise ConfigError(f"{name!r} is not a config field")
    hint = hints[name]
    try:
        if hint is bool:
            if text.lower() not in ("true", "false", "1", "0"):
                raise ValueError("true or false")
            value: Any = text.lower() in ("true", "1")
        elif typing.get_origin(hint) is Literal:
            value = text
        else:
            value = hint(text)
        Config(**{name: value})  # the field's own checks
    except (ValueError, TypeError, ConfigError) as e:
        raise ConfigError(f"{name}: bad value {text!r}" + (f" ({e})" if str(e) else "")) from None
    return value


def markdown() -> str:
    """docs/configuration.md: every field, by section, with its flag, default and docstring
    (generated: `python -m aec_dist.flags > docs/configuration.md`; a test checks it is current)."""
    hints, docs, sections = typing.get_type_hints(Config), field_docs(), field_groups()
    lines = ["# Configuration", "",
             "Every flag of `python -m aec_dist.launch` (and `aec_dist.sweep`, `aec_dist.evaluate`'s checkpoints) "
             "is a field of one dataclass, `aec_dist/config.py`. `--config FILE.json|.toml` reads field values "
             "from a file; flags override it. Bad values are refused at start-up with the field's name.", "",
             "Generated from the dataclass's docstrings by `python -m aec_dist.flags > docs/configuration.md`: "
             "edit the docstrings, not this page.", ""]
    current = None
    for f in dataclasses.fields(Config):
        if sections.get(f.name) != current:
            current = sections.get(f.name)
            lines += ["", f"## {current}", "", "| flag | default | meaning |", "|---|---|---|"]
        hint = hints[f.name]
        kind = ("|".join(typing.get_args(hint)) if typing.get_origin(hint) is Literal
                else "" if hint is bool else hint.__name__.upper())
        flag = f"`--{f.name.replace('_', '-')}" + (f" {kind}`" if kind else "` / `--no-" + f.name.replace("_", "-") + "`")
        meaning = docs.get(f.name, "").replace("|", "\\|")
        lines.append(f"| {flag} | `{f.default!r}` | {meaning} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    print(markdown(), end="")

"""A sweep's grid: seeds x rewards x config fields, as named trials in the order they run."""

from __future__ import annotations

import dataclasses

from aec_dist.config import Config, ConfigError
from aec_dist.flags import parse_value

PER_TRIAL = ("seed", "reward", "run_dir", "resume", "grpc_address", "grpc_token", "grpc_token_file", "storage",
             "storage_sync_s")
"""Config fields a sweep sets per trial, or that name one run's own place (its token, its durable copy): not
flags of a sweep."""


class SweepError(ValueError):
    pass


def parse_seeds(text: str) -> list[int]:
    """ "1-5", "1,3,7" or "1-3,8" -> the seeds in order, without repeats."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            for s in range(int(lo), int(hi) + 1) if sep else [int(lo)]:
                if s not in seeds:
                    seeds.append(s)
    except ValueError:
        raise SweepError(f"--seeds must be numbers and ranges like 1-5 or 1,3,7, got {text!r}") from None
    if not seeds:
        raise SweepError(f"--seeds {text!r} names no seed")
    return seeds


def parse_grid(items: list[str]) -> dict[str, list]:
    """["lr=1e-4,5e-4", ...] -> {field: [typed values]}, each value checked by Config."""
    names = {f.name for f in dataclasses.fields(Config)}
    grid: dict[str, list] = {}
    for item in items:
        field, sep, values = item.partition("=")
        field = field.strip().lstrip("-").replace("-", "_")
        if not sep or not values:
            raise SweepError(f"--grid takes FIELD=V1,V2,..., got {item!r}")
        if field not in names or field in PER_TRIAL:
            raise SweepError(f"--grid {field}: not a config field a sweep can vary"
                             + (" (use --seeds / --reward)" if field in ("seed", "reward") else ""))
        try:
            grid[field] = [parse_value(field, v.strip()) for v in values.split(",")]
        except ConfigError as e:
            raise SweepError(f"--grid {e}") from None
    return grid


def trials(seeds: list[int], rewards: list[str], grid: dict[str, list]) -> list[dict]:
    """Every combination, as {"name", "overrides"}; the name is the trial's directory. In the
    order they run (one at a time on a small cluster): seed by seed, each seed's groups
    together, so an interrupted sweep has compared its groups on the same seeds."""
    combos: list[dict] = [{}]
    for field, values in [("reward", rewards), *grid.items(), ("seed", seeds)]:
        combos = [{**c, field: v} for c in combos for v in values]
    combos.sort(key=lambda c: seeds.index(c["seed"]))  # (stable: the groups keep their order)
    return [{"name": "_".join(f"{k}-{_slug(v)}" for k, v in c.items()), "overrides": c} for c in combos]


def _slug(value) -> str:
    return "".join(ch if ch.isalnum() or ch in ".-" else "-" for ch in str(value).rstrip("/").split("/")[-1])

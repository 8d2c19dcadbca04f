"""Shared by the experiments: where their results live, and a result file with the machine."""

from __future__ import annotations

import json
from pathlib import Path

from aec_dist.hardware import machine

RESULTS = Path(__file__).parent / "results"

__all__ = ["RESULTS", "machine", "write_result"]


def write_result(name: str, result: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **result}, indent=2) + "\n")
    return path

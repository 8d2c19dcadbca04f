"""Shared by the benchmarks: machine description and result files."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from aec_dist.hardware import machine

RESULTS = Path(__file__).parent / "results"


def proc_cpu_s(pid: int | str) -> float:
    """CPU seconds (user + system) a process has used so far, from /proc/PID/stat."""
    fields = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def write_result(name: str, result: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps({"machine": machine(), **result}, indent=2) + "\n")
    return path


def timed(fn, repeat: int) -> float:
    """Mean seconds per call over `repeat` calls (after one warm-up call)."""
    fn()
    start = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - start) / repeat

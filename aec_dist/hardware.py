"""What a result was measured on: recorded with every benchmark, sweep and learning result,
since timings (and `--precision auto`) differ between CPU models."""

from __future__ import annotations

import os
import platform
import time


def cpu_model() -> str:
    """The model name, with family/model numbers and the vector extensions that matter here:
    two Xeons can share one model name ("Intel(R) Xeon(R) Processor @ 2.00GHz") and differ
    3x in speed (one with AMX-bf16, one without)."""
    name, family, model, flags = platform.processor() or "unknown", "", "", set()
    try:
        for line in open("/proc/cpuinfo"):
            key, _, value = line.partition(":")
            key, value = key.strip(), value.strip()
            if key == "model name":
                name = value
            elif key == "cpu family":
                family = value
            elif key == "model":
                model = value
            elif key == "flags":
                flags = set(value.split())
                break
    except OSError:
        pass
    simd = [f for f in ("amx_bf16", "avx512_bf16", "avx512f", "avx2") if f in flags]
    return f"{name} (family {family} model {model}; {', '.join(simd) or 'no AVX2'})" if family else name


def machine() -> dict:
    """CPU model, cores, the bf16 the CPU has natively and what `--precision auto` gives
    (they differ under AEC_NATIVE_BF16=0), and the versions that matter."""
    import torch

    from aec_dist.learner.precision import cpu_has_native_bf16, resolve_precision

    info = {"cpu": cpu_model(), "cores": os.cpu_count(), "cpu_native_bf16": cpu_has_native_bf16(),
            "native_bf16": resolve_precision("auto") == "bf16", "python": platform.python_version(),
            "torch": torch.__version__, "date": time.strftime("%Y-%m-%d %H:%M")}
    try:
        import ray

        info["ray"] = ray.__version__
    except ImportError:
        pass
    return info

"""The arithmetic of the autoencoders' gradients (--precision): bf16 where the CPU multiplies
it natively (AMX, AVX512-BF16), else fp32; AEC_NATIVE_BF16 overrides the probe (CI tests
both branches on one CPU)."""

from __future__ import annotations

import functools
import os

import torch

COMPUTE_DTYPE = {"fp32": torch.float32, "bf16": torch.bfloat16}


NATIVE_BF16_ENV = "AEC_NATIVE_BF16"
"""Set to 0 to make `--precision auto` act as on a CPU without native bf16 (fp32), on any
machine: how CI tests that branch on a CPU that has it. 1 insists on native bf16 and is
refused where the CPU has none (bf16 would be emulated, ~70x slower than fp32)."""


class PrecisionError(ValueError):
    """AEC_NATIVE_BF16 asks for what this CPU cannot do, or is not 0 or 1."""


@functools.cache
def cpu_has_native_bf16() -> bool:
    """The CPU's own answer: bf16 products in hardware (AMX or AVX512-BF16)."""
    try:
        return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())
    except AttributeError:  # a torch without these probes: stay safe
        return False


def native_bf16() -> bool:
    """Whether `--precision auto` treats this CPU as having native bf16: the CPU's answer,
    unless AEC_NATIVE_BF16 overrides it (the one place the variable is read)."""
    value = os.environ.get(NATIVE_BF16_ENV, "").strip()
    if value == "":
        return cpu_has_native_bf16()
    if value == "0":
        return False
    if value == "1":
        if not cpu_has_native_bf16():
            raise PrecisionError(f"{NATIVE_BF16_ENV}=1, but this CPU has no native bf16 (no AMX, no AVX512-BF16): "
                                 f"bf16 would be emulated and far slower than fp32; unset it (auto then gives fp32)")
        return True
    raise PrecisionError(f"{NATIVE_BF16_ENV} must be 0 or 1 (or unset), got {value!r}")


def resolve_precision(precision: str, device: str = "cpu") -> str:
    """"auto" -> "bf16" on a CPU with native bf16 products (AMX or AVX512-BF16: there the
    update is ~2x faster and learns the same, experiments/results/learning), else "fp32"
    (emulated bf16 is slower than fp32); on a CUDA device, "bf16" where it has bf16."""
    if precision != "auto":
        return precision
    if device == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    return "bf16" if native_bf16() else "fp32"

"""--precision: the native-bf16 probe, what auto gives, and the AEC_NATIVE_BF16 override."""

import os

import pytest

from aec_dist.learner.precision import NATIVE_BF16_ENV, PrecisionError, cpu_has_native_bf16, native_bf16, resolve_precision


def _cpuinfo_flags() -> set[str]:
    for line in open("/proc/cpuinfo"):
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()



def test_the_native_bf16_probe_agrees_with_the_cpus_flags():
    assert cpu_has_native_bf16() == bool(_cpuinfo_flags() & {"amx_bf16", "avx512_bf16"})



@pytest.mark.precision
def test_auto_precision_is_bf16_exactly_where_bf16_is_native():
    """Derived from the detection (and AEC_NATIVE_BF16, which CI sets to 0 in a second pass),
    never from the machine the test was written on."""
    assert resolve_precision("fp32") == "fp32" and resolve_precision("bf16") == "bf16"
    assert resolve_precision("auto") == ("bf16" if native_bf16() else "fp32")
    if os.environ.get(NATIVE_BF16_ENV) == "0":
        assert resolve_precision("auto") == "fp32"



def test_the_override_forces_fp32_anywhere_and_native_bf16_only_where_it_exists(monkeypatch):
    monkeypatch.setenv(NATIVE_BF16_ENV, "0")
    assert not native_bf16() and resolve_precision("auto") == "fp32"
    monkeypatch.setenv(NATIVE_BF16_ENV, "1")
    if cpu_has_native_bf16():
        assert resolve_precision("auto") == "bf16"
    else:
        with pytest.raises(PrecisionError, match="no native bf16"):
            resolve_precision("auto")
    monkeypatch.setenv(NATIVE_BF16_ENV, "yes")
    with pytest.raises(PrecisionError, match="must be 0 or 1"):
        resolve_precision("auto")
    assert resolve_precision("fp32") == "fp32"  # an explicit precision never reads it

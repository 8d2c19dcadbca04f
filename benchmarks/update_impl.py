"""The update's two implementations: autograd on networks.py (eager, and torch.compile'd)
against the fused GEMM kernel, the baseline, measured in the same run.

    python -m benchmarks.update_impl [--repeat N] [--quick]

One update (`compute_gradients`) on a batch of 200 at 1 torch thread, fp32, and bf16
where the CPU has it natively (`native_bf16`). Each row also gives its first call (a
compiled row compiles there: minutes, less with inductor's on-disk cache from an earlier
run) and its largest difference from the fused gradient, relative to its largest element
(fp32, a batch of 200: ~3e-4, a few critic max-pool choices moved by the fused codes'
last bits; the autoencoders' part ~1e-5). A compile that fails is a row saying why.
--quick: 2 timed calls per row, fp32 only, nothing written (a check that it runs).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

from aec_dist.learner.networks import init_weights
from aec_dist.learner.precision import native_bf16
from aec_dist.learner.update import autograd_gradients, compute_gradients, whole_loss
from benchmarks.common import write_result
from benchmarks.learner import BATCH, batch_of

COMPILE_MODES = ("max-autotune", "default")


def _rows(net, batch, precision: str) -> list[tuple[str, Callable[[], np.ndarray]]]:
    """(name, one update -> gradient), the baseline first; each compiled loss is made
    where its row runs (after a reset, so no mode reuses another's graphs)."""
    def compiled(mode: str) -> Callable[[], np.ndarray]:
        loss = None

        def update() -> np.ndarray:
            nonlocal loss
            if loss is None:
                torch._dynamo.reset()
                loss = torch.compile(whole_loss, mode=mode)
            return autograd_gradients(net, batch, precision, loss=loss)[0]
        return update

    return [("fused", lambda: compute_gradients(net, batch, precision, impl="fused")[0]),
            ("autograd eager", lambda: autograd_gradients(net, batch, precision)[0]),
            *[(f"autograd compiled {mode}", compiled(mode)) for mode in COMPILE_MODES]]


def run(repeat: int = 10, quick: bool = False) -> dict:
    net, _ = init_weights(0)
    batch = batch_of(np.random.default_rng(0))
    precisions = ("fp32", "bf16") if native_bf16() and not quick else ("fp32",)
    result: dict = {"batch": BATCH, "threads": 1, "repeat": repeat, "rows": [],
                    "skipped": [] if "bf16" in precisions else
                    ["bf16: " + ("--quick" if quick else "this CPU has no native bf16")]}
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        for precision in precisions:
            baseline = reference = None
            for name, update in _rows(net, batch, precision):
                print(f"  {name}, {precision} ...", flush=True)
                row: dict = {"impl": name, "precision": precision}
                start = time.perf_counter()
                try:
                    gradient = update()  # a compiled row compiles here
                except Exception as e:  # noqa: BLE001 - a failed compile is a result, the other rows go on
                    row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"[:300]
                    result["rows"].append(row)
                    print(f"    failed: {row['error']}", flush=True)
                    continue
                row["first_call_s"] = time.perf_counter() - start
                times = []
                for _ in range(repeat):
                    t = time.perf_counter()
                    update()
                    times.append(time.perf_counter() - t)
                row["update_s_median"] = statistics.median(times)
                row["update_s_min"] = min(times)
                if reference is None:
                    baseline, reference = row["update_s_median"], gradient
                row["time_vs_fused"] = row["update_s_median"] / baseline
                row["max_difference_vs_fused"] = float(np.abs(gradient - reference).max() / np.abs(reference).max())
                result["rows"].append(row)
    finally:
        torch.set_num_threads(before)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeat", type=int, default=10, help="timed updates per row (after the first call)")
    parser.add_argument("--quick", action="store_true", help="2 timed updates per row, fp32 only, no result file")
    args = parser.parse_args()
    start = time.perf_counter()
    result = run(repeat=2 if args.quick else args.repeat, quick=args.quick)
    result["wall_s"] = time.perf_counter() - start
    print(f"update on a batch of {BATCH}, 1 thread, median of {result['repeat']} (time against the fused kernel):")
    for r in result["rows"]:
        if "error" in r:
            print(f"  {r['impl']:32s} {r['precision']}: failed ({r['error']})")
        else:
            print(f"  {r['impl']:32s} {r['precision']}: {r['update_s_median'] * 1e3:7.1f} ms = {r['time_vs_fused']:5.2f}x "
                  f"(first call {r['first_call_s']:.1f} s; gradient max difference {r['max_difference_vs_fused']:.1e})")
    for line in result["skipped"]:
        print(f"skipped {line}")
    print(f"took {result['wall_s']:.0f} s" + ("" if args.quick else f"; wrote {write_result('update_impl', result)}"))


if __name__ == "__main__":
    main()

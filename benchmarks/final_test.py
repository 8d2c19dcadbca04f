"""The evaluation's cost at the end of a run: the final large test in one process against split
over the run's idle CPUs, and a cross test of 100 stimuli against 20.

    python -m benchmarks.final_test RUN [--large-stimuli 100]

RUN is a trained run directory (its checkpoint: the frames a trained head sees are those of the
final test of a real run). Each case continues it by 20 episodes through the real entry point
(`aec_dist.launch --resume`, its own embedded Ray, into a temporary folder) with a periodic test
at +10 (so the periodic evaluator's frame cache is as warm as at the end of a run) and reads the
final large test's wall time (perf/eval_s) from the log: --workers 1 gives one part, --workers 2
two (the final test is split over the CPUs the workers held). The cross test is
aec_dist.sweep's (one process) on the run's own stimuli. Writes benchmarks/results/final_test.json.
Run nothing else meanwhile.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from aec_dist.learner import checkpoint
from aec_dist.logs import read_jsonl
from benchmarks.common import machine, write_result


def final_test_s(run: Path, workers: int, large: int) -> dict:
    episodes = checkpoint.load(run).counters["episodes"]
    with tempfile.TemporaryDirectory(prefix="aec_final_") as tmp:
        cmd = [sys.executable, "-m", "aec_dist.launch", "--resume", str(run), "--run-dir", f"{tmp}/run",
               "--episodes", str(episodes + 20), "--workers", str(workers), "--eval-every", "10",
               "--eval-large-every", "0", "--override", f"eval_large_stimuli={large}", "--address", "local",
               "--no-tensorboard", "--grpc-address", "127.0.0.1:0", "--log-every", "60"]
        start = time.perf_counter()
        out = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - start
        if out.returncode != 0:
            raise RuntimeError(out.stdout + out.stderr)
        (final,) = [r for r in read_jsonl(Path(tmp) / "run" / "metrics.jsonl") if r.get("eval/large")]
    return {"workers": workers, "parts": final.get("eval/parts", 1), "final_test_s": final["perf/eval_s"],
            "final_test_cpu_s": final["perf/eval_cpu_s"], "launch_wall_s": wall}


def cross_test_s(run: Path, stimuli: int) -> float:
    from aec_dist.learner import evaluation
    from aec_dist.learner.agent import Agent
    from aec_dist.sim.env import BinocularHeadEnv

    ckpt = checkpoint.load(run)
    env = BinocularHeadEnv(ckpt.config)
    try:
        start = time.perf_counter()
        evaluation.test_error(env, Agent.from_weights(ckpt.tested_weights()[0]), n_stimuli=stimuli,
                              distance=ckpt.config.eval_distance)
        return time.perf_counter() - start
    finally:
        env.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--large-stimuli", type=int, default=100)
    args = parser.parse_args()
    m = machine()
    print(f"machine: {m['cpu']}, {m['cores']} cores", flush=True)
    cases = [final_test_s(args.run, w, args.large_stimuli) for w in (1, 2)]
    cross = {n: cross_test_s(args.run, n) for n in (100, 20)}
    result = {"run": str(args.run), "large_stimuli": args.large_stimuli, "final": cases,
              "split_speedup": cases[0]["final_test_s"] / cases[1]["final_test_s"],
              "cross_test_s": cross, "cross_ratio_20_vs_100": cross[20] / cross[100]}
    for c in cases:
        print(f"final large test, {c['parts']} part(s): {c['final_test_s']:.1f} s (CPU {c['final_test_cpu_s']:.1f} s "
              "of the large evaluator)")
    print(f"split speedup {result['split_speedup']:.2f}x; cross test 100 stimuli {cross[100]:.1f} s, 20 stimuli "
          f"{cross[20]:.1f} s ({result['cross_ratio_20_vs_100']:.2f})")
    write_result("final_test", result)


if __name__ == "__main__":
    main()

"""The test's own noise floor: one frozen checkpoint tested on many stimuli.

    python -m experiments.noise_floor CHECKPOINT_OR_RUN_DIR [--stimuli 100] [--subset 20]
                                     [--weights tested|raw] [--window 3000 5000] [--from-log]

Tests the checkpoint's weights (the tested policy's: averaged with --ema-decay, unless
--weights raw) on --stimuli test stimuli x the paper's 16 starts, then reports per joint,
by resampling stimuli:
- the sd of a --subset-stimulus mean over random subsets (without replacement) of the
  tested stimuli: how far the periodic test's value can be from the many-stimulus one
  because of which stimuli it shows (16-start statistic and 4-start one);
- the bootstrap sd of the many-stimulus mean itself (the large test's own sd);
and, beside them, the run's own test-to-test spread (the sd of consecutive differences of
the periodic test over the --window of episodes, from the run directory's log): the
weights moving between tests, on the test's fixed stimuli. Writes
experiments/results/noise_floor.json. The test takes ~11 min for 100 stimuli on a slow
2-core machine (one core). With --from-log (a run directory) the run's own last large
test in tests.jsonl (the same weights, stimuli and starts) is read instead of testing again.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from aec_dist.learner import checkpoint, evaluation
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import make_network
from aec_dist.logs import read_jsonl
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import JOINTS
from experiments.common import write_result

RESAMPLES = 4000


def subset_sd(per_stimulus: np.ndarray, subset: int, rng: np.random.Generator) -> float:
    """The sd of the mean of `subset` stimuli drawn without replacement."""
    n = len(per_stimulus)
    means = [per_stimulus[rng.choice(n, subset, replace=False)].mean() for _ in range(RESAMPLES)]
    return float(np.std(means))


def floor(final: dict[str, np.ndarray], starts: tuple[float, ...], subset: int) -> dict:
    """Per joint, from every run's error (starts x stimuli): the statistics of all stimuli
    and the sd of a subset's mean (16 starts and the 4-start one)."""
    rng = np.random.default_rng(0)
    four = [i for i, s in enumerate(starts) if s in evaluation.SPEC_STARTS]
    out = {}
    for j in JOINTS:
        errors = np.abs(np.asarray(final[j]))
        stats = evaluation.summarise(errors, starts)
        out[j] = {"mean": stats["mean"], "ci_lo": stats["ci_lo"], "ci_hi": stats["ci_hi"],
                  "sd_of_mean": stats["sd_of_mean"], "mean_4start": stats["mean_4start"],
                  f"sd_of_{subset}_stimulus_mean": subset_sd(errors.mean(axis=0), subset, rng),
                  f"sd_of_{subset}_stimulus_mean_4start": subset_sd(errors[four].mean(axis=0), subset, rng),
                  "worst_fifth_share": float(np.sort(errors.mean(axis=0))[-len(errors[0]) // 5:].sum()
                                             / errors.mean(axis=0).sum())}
    return out


def test_to_test_sd(records: list[dict], window: tuple[int, int], prefix: str = "errors/test_") -> dict:
    """Per joint: the sd of consecutive differences of the periodic test within the window
    of episodes (None where fewer than 3 tests fall in it); `records` are a run's metrics.jsonl."""
    tests = [r for r in records if f"{prefix}pan" in r
             and window[0] <= r["step"] <= window[1]]
    out = {}
    for j in JOINTS:
        values = np.array([r[f"{prefix}{j}"] for r in tests])
        out[j] = float(np.diff(values).std(ddof=1)) if len(values) >= 3 else None
    return {"tests": len(tests), "window": list(window), **out}


def from_log(args: argparse.Namespace) -> None:
    """The floor of the run's last large test, as logged (per run, starts x stimuli)."""
    large = [r for r in read_jsonl(args.checkpoint / "tests.jsonl") if r.get("large")]
    if not large:
        raise SystemExit(f"{args.checkpoint / 'tests.jsonl'} holds no large test")
    last = large[-1]
    key = "raw_final" if args.weights == "raw" and "raw_final" in last else "final"
    final = {j: np.array(last[key][j]) for j in JOINTS}
    result = {"run_dir": str(args.checkpoint), "episodes": last["step"], "from_log": True,
              "weights": "raw" if key == "raw_final" else last.get("weights", "raw"),
              "stimuli": int(final["pan"].shape[1]), "subset": args.subset, "starts": len(last["starts"]),
              "floor": floor(final, tuple(last["starts"]), args.subset),
              "run_test_to_test": test_to_test_sd(list(read_jsonl(args.checkpoint / "metrics.jsonl")), tuple(args.window),
                                                  "errors/test_raw_" if key == "raw_final" else "errors/test_")}
    report(result, args.subset)


def report(result: dict, k: int) -> None:
    print(f"{result['stimuli']} stimuli x {result['starts']} starts ({result['weights']} weights, "
          f"episode {result['episodes']})")
    print(f"{'joint':9} {'mean':>6} {'90% interval':>14} {'sd of mean':>10} {f'sd {k}-subset':>12} "
          f"{f'sd {k}-subset 4-start':>20} {'run test-to-test sd':>20}")
    for j in JOINTS:
        f = result["floor"][j]
        run = result.get("run_test_to_test", {}).get(j)
        print(f"{j:9} {f['mean']:6.3f} [{f['ci_lo']:5.3f}, {f['ci_hi']:5.3f}] {f['sd_of_mean']:10.3f} "
              f"{f[f'sd_of_{k}_stimulus_mean']:12.3f} {f[f'sd_of_{k}_stimulus_mean_4start']:20.3f} "
              f"{'-' if run is None else f'{run:.3f}':>20}")
    print("wrote", write_result("noise_floor", result))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a checkpoint file, or a run directory holding one")
    parser.add_argument("--stimuli", type=int, default=100)
    parser.add_argument("--subset", type=int, default=20, help="stimuli of the periodic test")
    parser.add_argument("--weights", choices=["tested", "raw"], default="tested")
    parser.add_argument("--window", type=int, nargs=2, default=(3000, 5000), metavar=("FROM", "TO"))
    parser.add_argument("--from-log", action="store_true",
                        help="read the run's last large test from RUN_DIR/tests.jsonl instead of testing again")
    args = parser.parse_args()
    if args.from_log:
        return from_log(args)
    ckpt = checkpoint.load(args.checkpoint)
    weights, kind = ckpt.tested_weights(raw=args.weights == "raw")
    config = ckpt.config.replace(eval_large_stimuli=max(args.stimuli, ckpt.config.eval_stimuli), tensorboard=False)
    env = BinocularHeadEnv(config)
    net = make_network(ckpt.config.network)
    net.set_flat(weights)
    start = time.time()
    last = [0.0]

    def progress(done: int, total: int) -> None:
        if time.time() - last[0] >= 30 or done == total:
            last[0] = time.time()
            print(f"  {done}/{total} runs ({time.time() - start:.0f} s)", flush=True)

    try:
        test = evaluation.test_error(env, Agent(net), n_stimuli=args.stimuli, distance=config.eval_distance,
                                     progress=progress)
    finally:
        env.close()
    result = {"checkpoint": str(args.checkpoint), "version": ckpt.version, "episodes": ckpt.counters.get("episodes"),
              "weights": kind, "stimuli": args.stimuli, "subset": args.subset,
              "starts": len(test["starts"]), "test_s": time.time() - start,
              "floor": floor({j: np.array(test["final"][j]) for j in JOINTS}, tuple(test["starts"]), args.subset)}
    run_dir = args.checkpoint if args.checkpoint.is_dir() else args.checkpoint.parent
    if (run_dir / "metrics.jsonl").is_file():
        records = list(read_jsonl(run_dir / "metrics.jsonl"))
        result["run_test_to_test"] = test_to_test_sd(records, tuple(args.window))
        if kind == "averaged":
            result["run_test_to_test_raw"] = test_to_test_sd(records, tuple(args.window), "errors/test_raw_")
    print(f"tested in {result['test_s']:.0f} s")
    report(result, args.subset)


if __name__ == "__main__":
    main()

"""The report's protocol (aec_dist.report.protocol.run_protocol: the controlled-error set, its
random-weight baseline, the behaviour set and the test) on one simulator with a frame cache,
the sets first, against the same four played as before 2026-12-23: the test first, on a
simulator without a cache. The same numbers either way (checked here); the renders differ.

    python -m benchmarks.protocol RUN [--stimuli 20] [--test-stimuli 20]

RUN is a trained run directory or checkpoint (a trained head's trajectories are the ones whose
frames repeat). 20 and 20 are a figure trial's settings (--protocol-stimuli, and its cross tests
on 20); `aec_dist.evaluate` tests on 100 by default. Writes benchmarks/results/protocol.json.
Run nothing else meanwhile.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from aec_dist.learner import checkpoint, evaluation
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import init_weights
from aec_dist.report.protocol import run_protocol
from aec_dist.sim.env import BinocularHeadEnv
from benchmarks.common import machine, write_result


def uncached(config, weights, n_stimuli: int, test_stimuli: int) -> dict:
    """The protocol as run_protocol played it before: test first, no frame cache."""
    env = BinocularHeadEnv(config)
    agent = Agent.from_weights(weights, config.network)
    d = config.eval_distance
    try:
        test = evaluation.test_error(env, agent, n_stimuli=test_stimuli, distance=d)
        controlled = evaluation.controlled_error_set(env, agent, n_stimuli=n_stimuli, distance=d)
        behaviour = evaluation.behaviour_set(env, agent, n_stimuli=n_stimuli, distance=d)
        random = evaluation.controlled_error_set(env, Agent(init_weights(config.seed + 1_000, config.network)[0]),
                                                 n_stimuli=n_stimuli, distance=d)
    finally:
        env.close()
    behaviour["pan_tilt_range_deg"] = config.pan_tilt_range_deg
    return {"test_error": test, "controlled": controlled, "behaviour": behaviour, "random_controlled": random}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path)
    parser.add_argument("--stimuli", type=int, default=20, help="stimuli of the sets")
    parser.add_argument("--test-stimuli", type=int, default=20, help="stimuli of the test")
    args = parser.parse_args()
    m = machine()
    print(f"machine: {m['cpu']}, {m['cores']} cores", flush=True)
    ckpt = checkpoint.load(args.run)
    config, (weights, _) = ckpt.config.replace(tensorboard=False), ckpt.tested_weights()
    start = time.perf_counter()
    before = uncached(config, weights, args.stimuli, args.test_stimuli)
    before_s = time.perf_counter() - start
    start = time.perf_counter()
    after = run_protocol(config, weights, args.stimuli, test_stimuli=args.test_stimuli)
    after_s = time.perf_counter() - start
    same = json.dumps(before, sort_keys=True) == json.dumps(after, sort_keys=True)
    result = {"run": str(args.run), "stimuli": args.stimuli, "test_stimuli": args.test_stimuli,
              "uncached_test_first_s": before_s, "cached_sets_first_s": after_s, "ratio": after_s / before_s,
              "same_results": same}
    print(f"protocol on {args.stimuli} stimuli, test on {args.test_stimuli}: test first, uncached {before_s:.1f} s; "
          f"one cached simulator, sets first {after_s:.1f} s ({result['ratio']:.2f}); the same results: {same}")
    write_result("protocol", result)
    if not same:
        raise SystemExit("the cached protocol's results differ from the uncached one's")


if __name__ == "__main__":
    main()

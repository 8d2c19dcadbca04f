"""The figure's third row: the untrained head (random weights, episode 0) on the trials' tests.

    python -m experiments.random_heads [--out experiments/results/figure] [--processes 2] [--test-stimuli 20]

For every seed with a trial file in OUT (OUT/<reward>-s<seed>.json, experiments.figure),
OUT/random-s<seed>.json: the test of init_weights(seed), the weights every trial of that seed
starts from (the reward does not change them), on the trial's stimuli and on each of its
cross-test sets, --test-stimuli each (the built-in set once), with the machine and the commit.
Seeds run in parallel processes (each test is deterministic, so the split changes no number).
A file is written once, as the trials' are; then run experiments.figure again for the table's
random row. 5 seeds x 2 sets x 20 stimuli: 9 min on 2 processes (2-core Zen 3 EPYC).
"""

from __future__ import annotations

import argparse
import json
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from experiments.figure import OUT, _round, is_trial_file


def random_head(trial: dict, n_stimuli: int) -> dict:
    """The untrained head's test on the trial's stimuli and on each cross-test set, n_stimuli each."""
    from aec_dist.config import Config
    from aec_dist.hardware import machine
    from aec_dist.learner.networks import init_weights
    from aec_dist.report.protocol import run_test
    from aec_dist.run.record import commit
    from aec_dist.run.trial import slim_test

    config = Config.from_dict(trial["config"]).replace(tensorboard=False)
    flat = init_weights(config.seed, config.network)[1].flat
    flags = {c["stimuli"]: "" if c["stimuli"] == "built-in" else c["stimuli"] for c in trial["cross_tests"]}
    tests = {stimuli: slim_test(run_test(config.replace(stimuli=stimuli), flat, n_stimuli))
             for stimuli in dict.fromkeys([config.stimuli, *flags.values()])}  # each --stimuli value once
    return {"reward": "random", "seed": config.seed, "weights": "init_weights(seed), version 0",
            "final_test": tests[config.stimuli],
            "cross_tests": [{"stimuli": name, **tests[flag]} for name, flag in flags.items()],
            "machine": machine(), "commit": commit()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--processes", type=int, default=2, help="seeds tested at once (one per core)")
    parser.add_argument("--test-stimuli", type=int, default=20,
                        help="stimuli per test (default: the periodic test's 20)")
    args = parser.parse_args()
    trials = {}
    for p in sorted(args.out.glob("*-s*.json")):
        if is_trial_file(p):
            t = json.loads(p.read_text())
            trials.setdefault(t["seed"], t)  # one per seed: the same start and tests for either reward
    todo = [t for seed, t in sorted(trials.items()) if not (args.out / f"random-s{seed}.json").is_file()]
    if not todo:
        print("every seed's random head is tested already")
        return
    with ProcessPoolExecutor(max(1, args.processes), mp_context=get_context("spawn")) as pool:
        for t, result in zip(todo, pool.map(random_head, todo, [args.test_stimuli] * len(todo))):
            path = args.out / f"random-s{t['seed']}.json"
            path.write_text(json.dumps(result, indent=1, default=_round) + "\n")
            print("wrote", path, {j: round(result["final_test"][j], 2) for j in ("pan", "tilt", "vergence")})


if __name__ == "__main__":
    main()

"""Learner mode learns: workers push episodes, the learner computes every update on real
batches of 200; within 200 episodes the losses fall and the test error falls below that of
the run's own random initial weights. (Moved from the suite, where it was its longest test:
the suite keeps learner mode's update equal to the single-process trainer's, bit for bit,
and the trainer's learning in tests/unit/learner/test_learning.py.)

    python -m experiments.learner_mode [--seed 1] [--episodes 200] [--run-dir DIR]

Seed 1 (the default) because its untrained policy drives the eyes to their limits (10.1 /
5.0 / 20.0 px on 4 stimuli); seed 3's scores 3.0 / 4.3 / 3.9, below a trained one's until
~1 500 episodes in either mode. Writes experiments/results/learning/learner-mode-s<seed>.json.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from aec_dist.config import Config
from aec_dist.learner.agent import Agent
from aec_dist.learner.evaluation import test_error
from aec_dist.learner.networks import init_weights
from aec_dist.logs import read_jsonl
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import JOINTS
from experiments.common import write_result

LOSSES = {"losses/ae_magno": 0.6, "losses/ae_parvo": 0.6, "losses/critic_vergence": 0.8}  # last 20 < factor x first 20


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--run-dir", type=Path, default=None, help="default: a temporary folder (the run owns an embedded Ray)")
    args = parser.parse_args()
    run = args.run_dir or Path(tempfile.mkdtemp(prefix="learner-mode-")) / "run"
    out = subprocess.run([sys.executable, "-m", "aec_dist.launch", "--address", "local", "--workers", "1", "--mode", "learner",
                          "--episodes", str(args.episodes), "--eval-every", "0", "--eval-stimuli", "4",
                          "--eval-large-stimuli", "4", "--seed", str(args.seed), "--no-tensorboard",
                          "--run-dir", str(run)], text=True)
    if out.returncode != 0:
        print(f"the launch failed (exit {out.returncode})", file=sys.stderr)
        return 1
    records = list(read_jsonl(run / "metrics.jsonl"))
    applied = [r for r in records if r.get("applied")]
    trained = [r for r in records if "errors/test_pan" in r][-1]
    env = BinocularHeadEnv(Config(seed=args.seed, eval_stimuli=4))
    try:
        untrained = test_error(env, Agent(init_weights(args.seed)[0]), n_stimuli=4)
    finally:
        env.close()
    losses = {loss: {"first_20": float(np.mean([r[loss] for r in applied[:20]])),
                     "last_20": float(np.mean([r[loss] for r in applied[-20:]])), "factor": factor}
              for loss, factor in LOSSES.items()}
    test = {j: {"trained": trained[f"errors/test_{j}"], "untrained": untrained[j]} for j in JOINTS}
    claims = {"one_update_per_episode": len(applied) == args.episodes,
              "never_stale": all(r["perf/staleness"] == 0 for r in applied),
              "losses_fall": all(v["last_20"] < v["factor"] * v["first_20"] for v in losses.values()),
              "test_below_untrained": sum(t["trained"] for t in test.values()) < sum(t["untrained"] for t in test.values())
              and test["vergence"]["trained"] < test["vergence"]["untrained"]}
    path = write_result(f"learning/learner-mode-s{args.seed}", {"seed": args.seed, "episodes": args.episodes,
                                                               "updates": len(applied),
                                                               "losses": losses, "test": test, "claims": claims})
    for loss, v in losses.items():
        print(f"{loss}: {v['first_20']:.4g} -> {v['last_20']:.4g} (needs < {v['factor']}x)")
    print("test error, trained / untrained: " + "  ".join(
        f"{j} {t['trained']:.2f} / {t['untrained']:.2f}" for j, t in test.items()))
    print(f"claims: {claims}; wrote {path}")
    return 0 if all(claims.values()) else 1


if __name__ == "__main__":
    sys.exit(main())

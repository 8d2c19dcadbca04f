"""Simulator steps/s and where the time goes, against the bare two-eye render.

    python -m benchmarks.sim [--steps N]

Baseline: two 96x96 TinyRenderer renders of the same scene (one per eye), nothing else.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from aec_dist.config import Config
from aec_dist.sim import BinocularHeadEnv
from benchmarks.common import timed, write_result


def run(steps: int = 2000, seed: int = 0) -> dict:
    env = BinocularHeadEnv(Config(seed=seed))
    env.reset(seed=seed)
    bare = timed(lambda: env.scene.render(env.head.state, env.distance), repeat=300)

    spent = {"render": 0.0, "texture": 0.0}

    def counted(what, fn):
        def wrapper(*args):
            t = time.perf_counter()
            out = fn(*args)
            spent[what] += time.perf_counter() - t
            return out
        return wrapper

    env.scene.render = counted("render", env.scene.render)
    env._next_view = counted("texture", env._next_view)  # crop choice, prefilter, texture load (every 4th episode)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for i in range(steps):
        if i % env.config.episode_length == 0:
            env.reset()  # seeded once above: the sequence goes on
        env.step(rng.integers(0, 9, size=3))
    total = time.perf_counter() - start
    env.close()
    per_step = total / steps
    # An episode of 10 steps renders 12 frames: a reset renders the two frames of the
    # first magno input (before and after one screen move), so it shows motion.
    result = {
        "bare_two_eye_render_ms": bare * 1e3,
        "step_ms_incl_reset": per_step * 1e3,
        "steps_per_s": steps / total,
        "ratio_step_vs_bare_render": per_step / bare,
        "split_ms_per_step": {
            "render (12 frames per 10 steps)": spent["render"] / steps * 1e3,
            "texture (crop, prefilter, load)": spent["texture"] / steps * 1e3,
            "rest (joints, retina, stacks)": (total - spent["render"] - spent["texture"]) / steps * 1e3,
        },
    }
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args()
    result = run(args.steps)
    print(f"bare two-eye 96x96 render : {result['bare_two_eye_render_ms']:.2f} ms  (baseline)")
    print(f"simulator step (amortised): {result['step_ms_incl_reset']:.2f} ms  "
          f"= {result['ratio_step_vs_bare_render']:.2f}x baseline, {result['steps_per_s']:.0f} steps/s")
    for k, v in result["split_ms_per_step"].items():
        print(f"  {k:38s} {v:6.2f} ms/step")
    print("wrote", write_result("sim", result))


if __name__ == "__main__":
    main()

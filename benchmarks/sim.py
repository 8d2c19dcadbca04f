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

    render_time = 0.0
    real_render = env.scene.render

    def counted_render(*args):
        nonlocal render_time
        t = time.perf_counter()
        out = real_render(*args)
        render_time += time.perf_counter() - t
        return out

    env.scene.render = counted_render
    rng = np.random.default_rng(seed)
    reset_time, start = 0.0, time.perf_counter()
    for i in range(steps):
        if i % env.config.episode_length == 0:
            t = time.perf_counter()
            env.reset()  # seeded once above: the sequence goes on (a texture per 4 episodes)
            reset_time += time.perf_counter() - t
        env.step(rng.integers(0, 9, size=3))
    total = time.perf_counter() - start
    env.close()
    per_step = total / steps
    # A reset renders two frames (the episode's first magno input) and, every fourth
    # episode, loads a new texture.
    result = {
        "bare_two_eye_render_ms": bare * 1e3,
        "step_ms_incl_reset": per_step * 1e3,
        "steps_per_s": steps / total,
        "ratio_step_vs_bare_render": per_step / bare,
        "split_ms_per_step": {
            "render": render_time / steps * 1e3,
            "reset_excl_render (texture, stimulus)": (reset_time - bare * steps / env.config.episode_length) / steps * 1e3,
            "rest": (total - render_time - reset_time + bare * steps / env.config.episode_length) / steps * 1e3,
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

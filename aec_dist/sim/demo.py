"""Play one episode with random actions and write what both eyes saw.

    python -m aec_dist.sim.demo [--out DIR] [--seed N] [--stimuli DIR]

Writes DIR/episode.png (one row per iteration: left eye | right eye, 96x96 each, at 2x)
and prints the ground-truth errors after each iteration.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np

from aec_dist.flags import build_parser, config_from_args
from aec_dist.sim import BinocularHeadEnv, StimulusError


def main(argv: list[str] | None = None) -> int:
    parser = build_parser("python -m aec_dist.sim.demo", __doc__.splitlines()[0],
                          fields=["seed", "stimuli", "screen_width_deg", "episode_length"])
    parser.add_argument("--out", default="runs/demo", help="folder for episode.png")
    args = parser.parse_args(argv)
    config = config_from_args(args, parser)
    try:
        env = BinocularHeadEnv(config)
    except StimulusError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    _, info = env.reset(seed=config.seed)
    env.action_space.seed(config.seed)
    print(f"stimulus {info['stimulus']}, screen at {info['distance']:.2f} m, "
          f"speed {np.hypot(*info['screen_speed']):.2f} px/iteration")
    rows = [env.render()]
    print("iteration  pan(px/it)  tilt(px/it)  vergence(px)")
    print(f"{0:9d}  {info['errors']['pan']:10.2f}  {info['errors']['tilt']:11.2f}  {info['errors']['vergence']:12.2f}")
    truncated = False
    while not truncated:
        _, _, _, truncated, info = env.step(env.action_space.sample())
        rows.append(env.render())
        e = info["errors"]
        print(f"{info['iteration']:9d}  {e['pan']:10.2f}  {e['tilt']:11.2f}  {e['vergence']:12.2f}")
    env.close()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sheet = cv2.resize(np.concatenate(rows, axis=0), None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST)
    cv2.imwrite(str(out / "episode.png"), sheet[:, :, ::-1])
    print(f"wrote {out / 'episode.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

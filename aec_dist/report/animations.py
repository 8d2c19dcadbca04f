"""Behaviour episodes as GIFs: the untrained head beside the trained one."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aec_dist.config import Config
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import init_weights
from aec_dist.report.figures import UNITS, joint_limit_note
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import JOINTS

ANIMATED_STARTS = {"vergence": 4.0, "pan": 4.0, "tilt": -4.0}
"""The behaviour episodes the report animates: one start per joint (test stimulus 0, 2 m)."""
ANIMATION_ITERATIONS = 20


def record_episode(env: BinocularHeadEnv, agent: Agent, joint: str, start: float, iterations: int,
                   distance: float) -> dict:
    """One greedy behaviour episode (the other joints at zero error): both eyes' fine
    views (32x32 RGB each) and the three joints' errors, at every iteration."""
    env.reset(options={"stimulus": 0, "distance": distance, f"{joint}_error": start})
    frames, errors = [], []
    for i in range(iterations + 1):
        fine = env.magno()[0, 6:]  # the current frame's fine scale: [L, R], 3 channels each
        frames.append(np.concatenate([fine[:3].transpose(1, 2, 0), fine[3:].transpose(1, 2, 0)], axis=1))
        errors.append([env.errors()[j] for j in JOINTS])
        if i < iterations:
            env.step(agent.look(env.magno()).q.argmax(axis=1))
    return {"frames": np.stack(frames), "errors": np.array(errors)}


def animate(config: Config, weights: np.ndarray, out: Path) -> dict[str, str]:
    """A GIF per animated start: the untrained head (random weights) beside the trained one,
    both eyes' fine views and the joint errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = BinocularHeadEnv(config)
    heads = {"untrained (random weights)": Agent(init_weights(config.seed + 1_000, config.network)[0]),
             "trained": Agent.from_weights(weights, config.network)}
    figures: dict[str, str] = {}
    try:
        for joint, start in ANIMATED_STARTS.items():
            episodes = {name: record_episode(env, agent, joint, start, ANIMATION_ITERATIONS, config.eval_distance)
                        for name, agent in heads.items()}
            fig, axes = plt.subplots(2, 2, figsize=(8, 6), gridspec_kw={"height_ratios": [1, 1.1]})
            images, lines = [], []
            column = JOINTS.index(joint)
            reach = max(float(np.abs(e["errors"][:, column]).max()) for e in episodes.values())
            limit = max(5.0, min(30.0, reach + 1.0))  # an untrained head may run far off
            for col, (name, episode) in enumerate(episodes.items()):
                ax = axes[0, col]
                images.append(ax.imshow(episode["frames"][0], interpolation="nearest"))
                ax.set_title(f"{name}\nleft | right eye, fine scale", fontsize=9)
                ax.axis("off")
                ax = axes[1, col]
                for k in range(len(JOINTS)):
                    ax.plot(episode["errors"][:, k], color="0.8", lw=0.8)
                lines.append(ax.plot([], [], "o-", color="C3", label=f"{joint} error")[0])
                ax.axhline(0, color="k", lw=0.6)
                ax.set_xlim(0, ANIMATION_ITERATIONS)
                ax.set_ylim(-limit, limit)
                ax.set_xlabel("iteration")
                ax.set_ylabel(UNITS[joint], fontsize=8)
                ax.legend(loc="upper right", fontsize=8)

            fig.suptitle(f"{joint} start {start:+g} ({UNITS[joint]}), test stimulus 0 at {config.eval_distance:g} m",
                         fontsize=10)
            name = f"behaviour_{joint}.gif"

            def update(i, episodes=episodes, images=images, lines=lines, column=column):
                for image, line, episode in zip(images, lines, episodes.values()):
                    image.set_data(episode["frames"][i])
                    line.set_data(np.arange(i + 1), episode["errors"][: i + 1, column])

            save_gif(fig, out / name, [*images, *lines], update)
            plt.close(fig)
            final = {n: float(e["errors"][-1, column]) for n, e in episodes.items()}
            limit_note = (joint_limit_note({"pan_tilt_range_deg": config.pan_tilt_range_deg, "starts": [start]})
                          if joint != "vergence" else "")
            figures[name] = (f"Animation: a {joint} error of {start:+g} {UNITS[joint]}, 20 greedy iterations, the "
                             f"other joints at zero error; grey, the other joints' errors; a blank view is the "
                             f"screen out of sight. Final {joint} error: "
                             + ", ".join(f"{n} {v:+.2f}" for n, v in final.items()) + "." + limit_note)
    finally:
        env.close()
    return figures


def save_gif(fig, path: Path, artists: list, update, frames: int = ANIMATION_ITERATIONS + 1, fps: int = 4) -> None:
    """The figure as a GIF of `frames` frames, `update(i)` moving the animated `artists`: the
    rest (axes, ticks, labels: ~90 % of a full draw) is drawn once and each frame redraws only
    the artists over it (the three GIFs: 5.8 s against ~20 s, 2-core EPYC beside a training run)."""
    from PIL import Image

    for a in artists:
        a.set_animated(True)  # left out of the full draw: the background holds none of them
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    pictures = []
    for i in range(frames):
        fig.canvas.restore_region(background)
        update(i)
        for a in artists:
            fig.draw_artist(a)
        # A fast octree palette per frame: PIL's default (median cut) took 0.92 s of a GIF's 21
        # frames against 0.20 (2-core EPYC), on plots and 32x32 views that need few colours.
        picture = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])
        pictures.append(picture.quantize(256, method=Image.Quantize.FASTOCTREE))
    pictures[0].save(path, save_all=True, append_images=pictures[1:], duration=1000 // fps, loop=0)

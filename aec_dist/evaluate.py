"""Evaluation report: the paper's figures and numbers from a checkpoint or a run directory.

    python -m aec_dist.evaluate CHECKPOINT_OR_RUN_DIR --out DIR [--stimuli DIR]
                                [--runs RUN_DIR ...] [--n-stimuli N]

Runs the SPEC §9 protocol on the checkpoint's weights (test error, controlled-error set,
behaviour set, and the controlled-error set again with random weights) and writes PNG
figures with the numbers behind each as JSON, plus index.html. Training curves come
from the run directory's metrics.jsonl, and from every --runs directory (runs with the
same reward are grouped: mean and spread over their seeds). --stimuli evaluates on the
images of any folder instead of the built-in test set (generalisation to unseen images).
"""

from __future__ import annotations

import argparse
import html
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from aec_dist.config import Config
from aec_dist.learner import checkpoint, evaluation
from aec_dist.learner.agent import Agent
from aec_dist.learner.networks import AECNet, init_weights
from aec_dist.logs import read_jsonl
from aec_dist.sim.env import BinocularHeadEnv
from aec_dist.sim.head import ACTIONS, JOINTS, deg_to_px
from aec_dist.sim.stimuli import StimulusError, StimulusSet

UNITS = {"pan": "px/iteration", "tilt": "px/iteration", "vergence": "px"}


class Progress:
    def __init__(self, what: str):
        self.what, self.start, self.last = what, time.time(), 0.0

    def __call__(self, done: int, total: int) -> None:
        now = time.time()
        if now - self.last >= 2 or done == total:
            self.last = now
            print(f"  {self.what}: {done}/{total} ({now - self.start:.0f} s)", flush=True)


def run_protocol(config: Config, weights: np.ndarray, n_stimuli: int) -> dict:
    """All of SPEC §9 for these weights, and the controlled-error set of random weights."""
    env = BinocularHeadEnv(config)
    net = AECNet()
    net.set_flat(weights)
    agent = Agent(net)
    d = config.eval_distance
    try:
        print("test error", flush=True)
        test = evaluation.test_error(env, agent, n_stimuli=n_stimuli, distance=d, progress=Progress("test error"))
        print("controlled-error set", flush=True)
        controlled = evaluation.controlled_error_set(env, agent, n_stimuli=n_stimuli, distance=d,
                                                     progress=Progress("controlled errors"))
        print("behaviour set", flush=True)
        behaviour = evaluation.behaviour_set(env, agent, n_stimuli=n_stimuli, distance=d,
                                             progress=Progress("behaviour"))
        behaviour["pan_tilt_range_deg"] = config.pan_tilt_range_deg  # for the figure's caption
        print("random-weight baseline", flush=True)
        random_net, _ = init_weights(config.seed + 1_000)
        random = evaluation.controlled_error_set(env, Agent(random_net), n_stimuli=n_stimuli, distance=d,
                                                 progress=Progress("random weights"))
    finally:
        env.close()
    return {"test_error": test, "controlled": controlled, "behaviour": behaviour, "random_controlled": random}


def policy_probabilities(controlled: dict) -> dict:
    """P(action | error) per joint: the share of test stimuli whose greedy action it is."""
    out = {"errors": controlled["errors"], "actions": controlled["actions"],
           "method": "greedy action counted over the test stimuli"}
    for joint in JOINTS:
        greedy = np.array(controlled[joint]["greedy_action_index"])  # (stimuli, errors)
        counts = np.stack([(greedy == a).sum(axis=0) for a in range(len(ACTIONS))])  # (actions, errors)
        out[joint] = (counts / greedy.shape[0]).tolist()
    return out


def claims(results: dict) -> dict:
    """The paper's claims about one trained agent as numbers (per joint, from run_protocol):
    - v_shape: reconstruction error at |error| = 4 over that at 0 (trained, and random
      weights): above 1 once the autoencoder has learnt the zero-error statistics (random: 1);
    - diagonal: the fraction of greedy actions that reduce a non-zero error, |e + a| < |e|
      (an action adds to the error, sim/head.py); a diagonal policy scores near 1;
    - within_1_after_1, _after_2: the fraction of behaviour-set runs (all starts and
      stimuli) whose error is below 1 after one and after two iterations; from_4_...: the
      same for the starts of 4 px (or px/iteration) either way, the paper's "errors of
      4 px are mostly removed in one or two iterations"."""
    controlled, random = results["controlled"], results["random_controlled"]
    errors = np.array(controlled["errors"])
    zero, four, nonzero = errors == 0, np.abs(errors) == 4, errors != 0

    def ratio(recon: list) -> float:
        recon = np.array(recon)  # (stimuli, errors)
        return float(recon[:, four].mean() / recon[:, zero].mean())

    out: dict = {}
    for joint in JOINTS:
        action = ACTIONS[np.array(controlled[joint]["greedy_action_index"])]  # (stimuli, errors)
        reduces = np.abs(errors + action) < np.abs(errors)
        runs = np.array(results["behaviour"]["trajectories"][joint])  # (starts, stimuli, iterations + 1)
        fours = runs[np.abs(np.array(results["behaviour"]["starts"])) == 4]
        out[joint] = {"v_shape_trained": ratio(controlled[joint]["recon"]), "v_shape_random": ratio(random[joint]["recon"]),
                      "diagonal": float(reduces[:, nonzero].mean()),
                      "within_1_after_1": float((np.abs(runs[:, :, 1]) < 1).mean()),
                      "within_1_after_2": float((np.abs(runs[:, :, 2]) < 1).mean()),
                      "from_4_within_1_after_1": float((np.abs(fours[:, :, 1]) < 1).mean()),
                      "from_4_within_1_after_2": float((np.abs(fours[:, :, 2]) < 1).mean())}
    return out


def training_curves(run_dirs: list[Path]) -> dict:
    """Per reward: episodes, the epsilon-greedy error at episode end (means over blocks of
    100 episodes) and the test errors, mean and spread over the runs (seeds)."""
    groups: dict[str, list[dict]] = {}
    for run_dir in run_dirs:
        log = run_dir / "metrics.jsonl"
        if not log.is_file():
            continue
        config = _run_config(run_dir)
        records = list(read_jsonl(log))
        train = [r for r in records if r.get("applied", True) and "errors/train_pan" in r]
        tests = [r for r in records if "errors/test_pan" in r]
        block = 100
        curve = {"run": str(run_dir), "seed": config.get("seed"),
                 "perturbations": [(r["step"], r["perturbation/text"]) for r in records if "perturbation/text" in r],
                 "train_episode": [train[min(i + block, len(train)) - 1]["step"] for i in range(0, len(train), block)],
                 "test_episode": [r["step"] for r in tests]}
        for j in JOINTS:
            curve[f"train_{j}"] = [float(np.mean([r[f"errors/train_{j}"] for r in train[i:i + block]]))
                                   for i in range(0, len(train), block)]
            curve[f"test_{j}"] = [r[f"errors/test_{j}"] for r in tests]
        curve["recovery"] = [recovery(tests, step, text, next_step)
                             for (step, text), next_step in zip(curve["perturbations"],
                                                                [s for s, _ in curve["perturbations"][1:]] + [None])]
        groups.setdefault(str(config.get("reward", "?")), []).append(curve)
    out = {}
    for reward, curves in groups.items():
        summary: dict = {"runs": curves, "perturbations": sorted({tuple(p) for c in curves for p in c["perturbations"]}),
                         **pool_runs(curves)}
        summary["episodes_to_subpixel"] = episodes_to_subpixel(summary, "_mean")
        out[reward] = summary
    return out


def pool_runs(curves: list[dict]) -> dict:
    """Mean and spread over runs (seeds) of their training and test curves, over the
    points all of them have: {kind}_episode, {kind}_{joint}_mean and _std."""
    out: dict = {}
    for kind in ("train", "test"):
        n = min(len(c[f"{kind}_episode"]) for c in curves)
        out[f"{kind}_episode"] = curves[0][f"{kind}_episode"][:n]
        for j in JOINTS:
            values = np.array([c[f"{kind}_{j}"][:n] for c in curves])
            out[f"{kind}_{j}_mean"] = values.mean(axis=0).tolist()
            out[f"{kind}_{j}_std"] = values.std(axis=0).tolist()
    return out


def recovery(tests: list[dict], step: int, text: str, until: int | None) -> dict:
    """Around a --perturb change at `step`: the last test error before it, the episodes
    after it until every joint's test error stays below 1 (None: not within the run, or
    before the next change), and the last test error before the next change."""
    before = [r for r in tests if r["step"] < step]
    after = [r for r in tests if r["step"] >= step and (until is None or r["step"] < until)]
    below = first_staying_below([r["step"] for r in after], [max(r[f"errors/test_{j}"] for j in JOINTS) for r in after])
    pick = lambda r: {j: r[f"errors/test_{j}"] for j in JOINTS} if r else None  # noqa: E731
    return {"step": step, "perturbation": text, "before": pick(before[-1] if before else None),
            "episodes_to_stay_below_1": None if below is None else below - step, "last": pick(after[-1] if after else None)}


def _joint_limit_note(behaviour: dict) -> str:
    """Pursuing the fastest start, the eyes reach the pan/tilt range within the 20
    iterations: say so, or the late rise of those lines reads as a failure of the policy."""
    if "pan_tilt_range_deg" not in behaviour:
        return ""
    limit = deg_to_px(behaviour["pan_tilt_range_deg"])
    speed = max(abs(s) for s in behaviour["starts"])
    return (f" Pursuing {speed:g} px/iteration, the eyes reach the +-{behaviour['pan_tilt_range_deg']:g} deg "
            f"pan/tilt range ({limit:.0f} px) after about {math.ceil(limit / speed)} iterations: the late rise "
            "of the fastest starts' pan and tilt errors is that joint limit (SPEC 3), not the policy.")


def _run_config(run_dir: Path) -> dict:
    if (run_dir / "run.json").is_file():
        return json.loads((run_dir / "run.json").read_text()).get("config", {})
    try:
        return checkpoint.load(run_dir).config.to_dict()
    except checkpoint.CheckpointError:
        return {}


def first_staying_below(episodes: list[int], values: list[float], threshold: float = 1.0) -> int | None:
    """The first episode from which every later value is below threshold (None: never)."""
    first = None
    for e, v in zip(episodes, values):
        first = (first if first is not None else e) if v < threshold else None
    return first


def episodes_to_subpixel(curve: dict, suffix: str = "") -> dict:
    """Per joint and for all: the first tested episode from which the test error stays < 1,
    in one run's curve (test_{joint}) or a pooled one (suffix "_mean")."""
    episodes = curve["test_episode"]
    return {name: first_staying_below(episodes, values) for name, values in
            [(j, curve[f"test_{j}{suffix}"]) for j in JOINTS]
            + [("all", [max(v) for v in zip(*(curve[f"test_{j}{suffix}"] for j in JOINTS))] if episodes else [])]}


def draw(results: dict, curves: dict, out: Path) -> dict[str, str]:
    """Every figure as a PNG; returns {file name: caption}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures: dict[str, str] = {}
    controlled, random = results["controlled"], results["random_controlled"]
    errors = np.array(controlled["errors"])

    # Trained weights on top, random weights below, each on its own scale: the random
    # level (~0.35) would flatten the trained V-shapes (~0.01) on a shared axis.
    fig, axes = plt.subplots(2, 3, figsize=(15, 7), layout="constrained")
    for col, j in enumerate(JOINTS):
        for row, (data, label) in enumerate(((controlled, "trained"), (random, "random weights"))):
            ax = axes[row, col]
            recon = np.array(data[j]["recon"])
            for curve in recon:
                ax.plot(errors, curve, color="tab:blue", lw=0.6, alpha=0.6)
            ax.plot(errors, recon.mean(axis=0), color="tab:red", lw=2, label="mean over stimuli")
            ax.set_xlabel(f"{j} error ({UNITS[j]})")
            ax.set_ylabel(f"{data[j]['pathway']} reconstruction error (MSE)")
            ax.set_title(f"{j}, {label}")
    axes[0, 0].legend()
    _save(fig, out / "reconstruction_vs_error.png", figures,
          "Reconstruction error (mean of both scales) against each joint's error, one blue curve per test "
          "stimulus, their mean in red; top: the trained autoencoders (V-shaped), bottom: random weights (flat).")

    fig, axes = plt.subplots(2, 3, figsize=(15, 7), layout="constrained")
    for col, j in enumerate(JOINTS):
        for row, (data, label) in enumerate(((controlled, "trained"), (random, "random weights"))):
            ax = axes[row, col]
            for scale, style in (("fine", "-"), ("coarse", "--")):
                ax.plot(errors, np.array(data[j][f"recon_{scale}"]).mean(axis=0), style, label=f"{scale} scale")
            ax.set_xlabel(f"{j} error ({UNITS[j]})")
            ax.set_ylabel("reconstruction error (MSE)")
            ax.set_title(f"{j}, {label}")
    axes[0, 0].legend(fontsize=8)
    _save(fig, out / "reconstruction_by_scale.png", figures,
          "Mean reconstruction error of each scale (fine: 9 deg, coarse: 27 deg) against each joint's error; "
          "top: trained, bottom: random weights.")

    policy = policy_probabilities(controlled)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), layout="constrained")
    for ax, j in zip(axes, JOINTS):
        image = ax.imshow(np.array(policy[j]), origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=1,
                          extent=[errors[0] - 0.25, errors[-1] + 0.25, -0.5, len(ACTIONS) - 0.5])
        ax.set_yticks(range(len(ACTIONS)), [f"{a:g}" for a in ACTIONS])
        ax.set_xlabel(f"{j} error ({UNITS[j]})")
        ax.set_ylabel("action (px)" if j == "vergence" else "action (px/iteration^2)")
        ax.set_title(j)
    fig.colorbar(image, ax=axes, label="P(action): share of stimuli choosing it greedily")
    _save(fig, out / "policy.png", figures,
          "Policy: probability of each action against the joint's error (greedy action counted over the test "
          "stimuli); a diagonal means the error is compensated.")

    behaviour = results["behaviour"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4), layout="constrained")
    for ax, j in zip(axes, JOINTS):
        traj = np.array(behaviour["trajectories"][j])  # (starts, stimuli, iterations + 1)
        t = np.arange(traj.shape[2])
        for s, start in enumerate(behaviour["starts"]):
            ax.plot(t, traj[s].mean(axis=0), lw=0.7, color=matplotlib.colormaps["coolwarm"]((start + 4) / 8))
        absolute = np.abs(traj).reshape(-1, traj.shape[2])
        mean, std = absolute.mean(axis=0), absolute.std(axis=0)
        ax.plot(t, mean, color="k", lw=2, label="mean |error| over all starts")
        ax.fill_between(t, mean - std, mean + std, color="k", alpha=0.15, label="+-1 std")
        ax.axhline(0, color="gray", lw=0.5)
        ax.set_xlabel("iteration")
        ax.set_ylabel(f"{j} error ({UNITS[j]})")
        ax.set_title(j)
    axes[0].legend(fontsize=8)
    _save(fig, out / "behaviour.png", figures,
          "Behaviour: each joint's error over 20 greedy iterations from every start in [-4, 4] (step 0.5; thin "
          "lines: mean per start, blue negative to red positive), mean absolute error +- std in black."
          + _joint_limit_note(behaviour))

    if curves:
        fig, axes = plt.subplots(2, 3, figsize=(15, 7), sharex=True, layout="constrained")
        for reward, c in curves.items():
            for col, j in enumerate(JOINTS):
                for row, kind in enumerate(("train", "test")):
                    x, m, s = (np.array(c[f"{kind}_episode"]), np.array(c[f"{kind}_{j}_mean"]),
                               np.array(c[f"{kind}_{j}_std"]))
                    if not len(x):
                        continue
                    ax = axes[row, col]
                    ax.plot(x, m, label=f'reward "{reward}" ({len(c["runs"])} run(s))')
                    ax.fill_between(x, np.maximum(m - s, 1e-3), m + s, alpha=0.2)
                    ax.set_yscale("log")
                    ax.axhline(1.0, color="k", lw=0.6, ls="--")
                    for step, text in c["perturbations"]:  # --perturb changes, marked where they took effect
                        ax.axvline(step, color="tab:red", lw=0.8, ls=":")
                        if row == 0:
                            ax.annotate(text, (step, 1), xycoords=("data", "axes fraction"), fontsize=6,
                                        color="tab:red", rotation=90, va="top", ha="right")
                    ax.set_ylabel(f"{j} {'end-of-episode error (eps-greedy)' if kind == 'train' else 'test error'}"
                                  f"\n({UNITS[j]})", fontsize=8)
        for ax in axes[1]:
            ax.set_xlabel("episode")
        axes[0, 0].legend(fontsize=8)
        _save(fig, out / "training_curves.png", figures,
              "Training: top, the absolute error at the end of each episode under epsilon-greedy (means over 100 "
              "episodes); bottom, the SPEC 9 test error; mean and spread over runs of each reward. Dotted red "
              "lines: --perturb changes of the head, at the episode they took effect.")
    return figures


def _save(fig, path: Path, figures: dict, caption: str) -> None:
    fig.savefig(path, dpi=80)
    import matplotlib.pyplot as plt

    plt.close(fig)
    figures[path.name] = caption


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
    """A GIF per animated start (Pillow, through matplotlib): the untrained head (random
    weights) beside the trained one, both eyes' fine views and the joint errors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    env = BinocularHeadEnv(config)
    trained = AECNet()
    trained.set_flat(weights)
    heads = {"untrained (random weights)": Agent(init_weights(config.seed + 1_000)[0]), "trained": Agent(trained)}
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

            def update(i, episodes=episodes, images=images, lines=lines, column=column):
                for image, line, episode in zip(images, lines, episodes.values()):
                    image.set_data(episode["frames"][i])
                    line.set_data(np.arange(i + 1), episode["errors"][: i + 1, column])
                return [*images, *lines]

            fig.suptitle(f"{joint} start {start:+g} ({UNITS[joint]}), test stimulus 0 at {config.eval_distance:g} m",
                         fontsize=10)
            name = f"behaviour_{joint}.gif"
            FuncAnimation(fig, update, frames=ANIMATION_ITERATIONS + 1, blit=True).save(
                out / name, writer=PillowWriter(fps=4))
            plt.close(fig)
            final = {n: float(e["errors"][-1, column]) for n, e in episodes.items()}
            limit_note = (_joint_limit_note({"pan_tilt_range_deg": config.pan_tilt_range_deg, "starts": [start]})
                          if joint != "vergence" else "")
            figures[name] = (f"Animation: a {joint} error of {start:+g} {UNITS[joint]}, 20 greedy iterations, the "
                             f"other joints at zero error; grey, the other joints' errors; a blank view is the "
                             f"screen out of sight. Final {joint} error: "
                             + ", ".join(f"{n} {v:+.2f}" for n, v in final.items()) + "." + limit_note)
    finally:
        env.close()
    return figures


def _or(value, text: str):
    return text if value is None else value


def write_index(out: Path, figures: dict[str, str], results: dict, curves: dict, source: str) -> None:
    test = results["test_error"]
    rows = "".join(f"<tr><td>{j}</td><td>{test[j]:.3f} {UNITS[j]}</td></tr>" for j in JOINTS)
    sub = "".join(f"<li>reward &quot;{html.escape(r)}&quot;: " + ", ".join(
        f"{k} {v if v is not None else 'not reached'}" for k, v in c["episodes_to_subpixel"].items()) + "</li>"
        for r, c in curves.items())
    body = "".join(f'<figure><img src="{name}" width="100%"><figcaption>{html.escape(caption)}</figcaption></figure>'
                   for name, caption in figures.items())
    fmt = lambda e: " / ".join(f"{e[j]:.2f}" for j in JOINTS) if e else "-"  # noqa: E731
    recoveries = "".join(
        f"<tr><td>{html.escape(str(run['seed']))}</td><td>{r['step']}</td><td>{html.escape(r['perturbation'])}</td>"
        f"<td>{fmt(r['before'])}</td><td>{_or(r['episodes_to_stay_below_1'], 'not within the run')}</td>"
        f"<td>{fmt(r['last'])}</td></tr>"
        for c in curves.values() for run in c["runs"] for r in run.get("recovery", []))
    (out / "index.html").write_text(
        f"<!doctype html><html><head><meta charset='utf-8'><title>aec_dist evaluation</title></head><body>"
        f"<h1>aec_dist evaluation</h1><p>{html.escape(source)}; {test['n_stimuli']} test stimuli at "
        f"{test['distance']} m.</p><h2>Test error (after {test['iterations']} greedy iterations from "
        f"errors -4, -2, 2, 4)</h2><table>{rows}</table>"
        + (f"<h2>Episodes to sub-pixel (first test from which all later ones are &lt; 1)</h2><ul>{sub}</ul>"
           if curves else "")
        + ("<h2>Recovery after each perturbation (test error pan / tilt / vergence)</h2><table><tr><th>seed</th>"
           "<th>episode</th><th>change</th><th>before</th><th>episodes until it stays &lt; 1</th><th>last</th></tr>"
           f"{recoveries}</table>" if recoveries else "") + f"{body}</body></html>\n")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m aec_dist.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("source", help="a checkpoint file, or a run directory holding checkpoint.pt")
    parser.add_argument("--out", required=True, help="folder for the figures, JSON and index.html")
    parser.add_argument("--stimuli", default=None, help="evaluate on this folder of images instead of the built-in set")
    parser.add_argument("--runs", nargs="*", default=[], help="more run directories for the training curves")
    parser.add_argument("--n-stimuli", type=int, default=None, help="test stimuli (default: the run's, 20)")
    args = parser.parse_args(argv)
    try:
        ckpt = checkpoint.load(args.source, expected_layout=AECNet().layout)
        config = ckpt.config.replace(tensorboard=False)
        if args.stimuli is not None:
            StimulusSet(args.stimuli)  # a bad folder fails now, naming the problem
            config = config.replace(stimuli=args.stimuli)
        if args.n_stimuli is not None:
            config = config.replace(eval_stimuli=args.n_stimuli)
    except (checkpoint.CheckpointError, StimulusError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = Path(args.source)
    run_dirs = ([source] if source.is_dir() else [source.parent]) + [Path(r) for r in args.runs]
    print(f"evaluating {source} (version {ckpt.version}) on {config.eval_stimuli} stimuli "
          f"from {config.stimuli or 'the built-in set'}", flush=True)
    results = run_protocol(config, ckpt.weights, config.eval_stimuli)
    curves = training_curves(run_dirs)
    for name, data in [("test_error", results["test_error"]), ("controlled_error_set", results["controlled"]),
                       ("behaviour_set", results["behaviour"]), ("random_weights_controlled_error_set",
                                                                 results["random_controlled"]),
                       ("policy", policy_probabilities(results["controlled"])), ("training_curves", curves),
                       ("claims", claims(results))]:
        (out / f"{name}.json").write_text(json.dumps(data) + "\n")
    figures = draw(results, curves, out)
    print("animations", flush=True)
    figures.update(animate(config, ckpt.weights, out))
    write_index(out, figures, results, curves, f"checkpoint {source}, version {ckpt.version}")
    t = results["test_error"]
    print("test error: " + "  ".join(f"{j} {t[j]:.3f}" for j in JOINTS))
    print(f"wrote {len(figures)} figures, their JSON and {out / 'index.html'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The report's figures as PNG, each with its caption."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from aec_dist.interfaces import CURVE_BLOCK
from aec_dist.report.protocol import policy_probabilities
from aec_dist.sim.head import ACTIONS, JOINTS, deg_to_px

UNITS = {"pan": "px/iteration", "tilt": "px/iteration", "vergence": "px"}


def joint_limit_note(behaviour: dict) -> str:
    """Pursuing the fastest start, the eyes reach the pan/tilt range within the 20
    iterations: say so, or the late rise of those lines reads as a failure of the policy."""
    if "pan_tilt_range_deg" not in behaviour:
        return ""
    limit = deg_to_px(behaviour["pan_tilt_range_deg"])
    speed = max(abs(s) for s in behaviour["starts"])
    return (f" Pursuing {speed:g} px/iteration, the eyes reach the +-{behaviour['pan_tilt_range_deg']:g} deg "
            f"pan/tilt range ({limit:.0f} px) after about {math.ceil(limit / speed)} iterations: the late rise "
            "of the fastest starts' pan and tilt errors is that joint limit (SPEC 3), not the policy.")


def draw(results: dict, curves: dict, out: Path) -> dict[str, str]:
    """Every figure as a PNG; returns {file name: caption}."""
    import matplotlib

    matplotlib.use("Agg")
    figures: dict[str, str] = {}
    for figure in (reconstruction_vs_error, reconstruction_by_scale, policy, behaviour):
        figure(results, out, figures)
    if curves:
        training_curves(curves, out, figures)
    return figures


def _grid(rows: int, height: float, **kwargs):
    """A figure of `rows` x 3 joints' axes (one column per joint)."""
    import matplotlib.pyplot as plt

    return plt.subplots(rows, 3, figsize=(15, height), layout="constrained", **kwargs)


def _trained_and_random(results: dict):
    return ((results["controlled"], "trained"), (results["random_controlled"], "random weights"))


def reconstruction_vs_error(results: dict, out: Path, figures: dict) -> None:
    # Trained weights on top, random weights below, each on its own scale: the random
    # level (~0.35) would flatten the trained V-shapes (~0.01) on a shared axis.
    errors = np.array(results["controlled"]["errors"])
    fig, axes = _grid(2, 7)
    for col, j in enumerate(JOINTS):
        for row, (data, label) in enumerate(_trained_and_random(results)):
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


def reconstruction_by_scale(results: dict, out: Path, figures: dict) -> None:
    errors = np.array(results["controlled"]["errors"])
    fig, axes = _grid(2, 7)
    for col, j in enumerate(JOINTS):
        for row, (data, label) in enumerate(_trained_and_random(results)):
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


def policy(results: dict, out: Path, figures: dict) -> None:
    controlled = results["controlled"]
    errors = np.array(controlled["errors"])
    probabilities = policy_probabilities(controlled)
    fig, axes = _grid(1, 4)
    for ax, j in zip(axes, JOINTS):
        image = ax.imshow(np.array(probabilities[j]), origin="lower", aspect="auto", cmap="viridis", vmin=0, vmax=1,
                          extent=[errors[0] - 0.25, errors[-1] + 0.25, -0.5, len(ACTIONS) - 0.5])
        ax.set_yticks(range(len(ACTIONS)), [f"{a:g}" for a in ACTIONS])
        ax.set_xlabel(f"{j} error ({UNITS[j]})")
        ax.set_ylabel("action (px)" if j == "vergence" else "action (px/iteration^2)")
        ax.set_title(j)
    fig.colorbar(image, ax=axes, label="P(action): share of stimuli choosing it greedily")
    _save(fig, out / "policy.png", figures,
          "Policy: probability of each action against the joint's error (greedy action counted over the test "
          "stimuli); a diagonal means the error is compensated.")


def behaviour(results: dict, out: Path, figures: dict) -> None:
    import matplotlib

    data = results["behaviour"]
    fig, axes = _grid(1, 4)
    for ax, j in zip(axes, JOINTS):
        traj = np.array(data["trajectories"][j])  # (starts, stimuli, iterations + 1)
        t = np.arange(traj.shape[2])
        for s, start in enumerate(data["starts"]):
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
          + joint_limit_note(data))


def training_curves(curves: dict, out: Path, figures: dict) -> None:
    fig, axes = _grid(2, 7, sharex=True)
    for reward, c in curves.items():
        for col, j in enumerate(JOINTS):
            for row, kind in enumerate(("train", "test")):
                _curve(axes[row, col], c, reward, j, kind, label_perturbations=row == 0)
    for ax in axes[1]:
        ax.set_xlabel("episode")
    axes[0, 0].legend(fontsize=8)
    _save(fig, out / "training_curves.png", figures,
          "Training: top, the absolute error at the end of each episode under epsilon-greedy (means over "
          f"{CURVE_BLOCK} episodes); bottom, the test error (the paper's 16 starts x the periodic test's "
          "stimuli), with its 90 % bootstrap interval over stimuli for one run or the spread over runs of each "
          "reward, and the large tests as squares with their intervals. Dotted red lines: --perturb changes of "
          "the head, at the episode they took effect.")


def _curve(ax, c: dict, reward: str, j: str, kind: str, label_perturbations: bool) -> None:
    """One reward's training or test curve of one joint: its spread (one run: its interval), its
    large tests, the --perturb changes."""
    x, m, s = np.array(c[f"{kind}_episode"]), np.array(c[f"{kind}_{j}_mean"]), np.array(c[f"{kind}_{j}_std"])
    if not len(x):
        return
    (line,) = ax.plot(x, m, label=f'reward "{reward}" ({len(c["runs"])} run(s))')
    run = c["runs"][0]
    if kind == "test" and len(c["runs"]) == 1 and f"test_{j}_ci_lo" in run:  # one run: its interval
        ax.fill_between(x, run[f"test_{j}_ci_lo"], run[f"test_{j}_ci_hi"], alpha=0.2, color=line.get_color())
    else:  # several: the spread over runs
        ax.fill_between(x, np.maximum(m - s, 1e-3), m + s, alpha=0.2, color=line.get_color())
    if kind == "test":
        for r in c["runs"]:
            if r.get("large_episode"):
                lo = np.array(r[f"large_{j}"]) - np.array(r[f"large_{j}_ci_lo"])
                hi = np.array(r[f"large_{j}_ci_hi"]) - np.array(r[f"large_{j}"])
                ax.errorbar(r["large_episode"], r[f"large_{j}"], yerr=[lo, hi], fmt="s", ms=4,
                            color=line.get_color(), capsize=3)
    ax.set_yscale("log")
    ax.axhline(1.0, color="k", lw=0.6, ls="--")
    for step, text in c["perturbations"]:  # --perturb changes, marked where they took effect
        ax.axvline(step, color="tab:red", lw=0.8, ls=":")
        if label_perturbations:
            ax.annotate(text, (step, 1), xycoords=("data", "axes fraction"), fontsize=6,
                        color="tab:red", rotation=90, va="top", ha="right")
    ax.set_ylabel(f"{j} {'end-of-episode error (eps-greedy)' if kind == 'train' else 'test error'}\n({UNITS[j]})",
                  fontsize=8)


def _save(fig, path: Path, figures: dict, caption: str) -> None:
    fig.savefig(path, dpi=80)
    import matplotlib.pyplot as plt

    plt.close(fig)
    figures[path.name] = caption

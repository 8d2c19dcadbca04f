"""Evaluation report: the paper's figures and numbers from a checkpoint or a run directory.

    python -m aec_dist.evaluate CHECKPOINT_OR_RUN_DIR --out DIR [--stimuli DIR]
                                [--runs RUN_DIR ...] [--n-stimuli N] [--test-stimuli N]
                                [--weights tested|raw] [--test-only] [--no-animations]

Runs the SPEC §9 protocol on the checkpoint's tested weights (the averaged ones of a run
with --ema-decay; --weights raw: the raw ones, which act and compute rewards): the test
(the paper's 16 starts on the large test's stimuli), the controlled-error set, the
behaviour set, and the controlled-error set again with random weights, and writes PNG
figures with the numbers behind each as JSON, plus index.html. Training curves come
from the run directory's metrics.jsonl, and from every --runs directory (runs with the
same reward are grouped: mean and spread over their seeds). --stimuli evaluates on the
images of any folder instead of the built-in test set (generalisation to unseen images);
--test-only runs the test alone and writes test_error.json (no sets, figures or GIFs).
This module is the command line; the pipeline is aec_dist.report.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from aec_dist.sim.head import JOINTS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m aec_dist.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("source", help="a checkpoint file, or a run directory holding checkpoint.pt")
    parser.add_argument("--out", required=True, help="folder for the figures, JSON and index.html")
    parser.add_argument("--stimuli", default=None, help="evaluate on this folder of images instead of the built-in set")
    parser.add_argument("--runs", nargs="*", default=[], help="more run directories for the training curves")
    parser.add_argument("--n-stimuli", type=int, default=None,
                        help="stimuli of the controlled-error and behaviour sets (default: the run's eval_stimuli, 20)")
    parser.add_argument("--test-stimuli", type=int, default=None,
                        help="stimuli of the test (default: the run's large test, eval_large_stimuli, 100)")
    parser.add_argument("--weights", choices=["tested", "raw"], default="tested",
                        help="the tested policy's weights (averaged where the run kept them) or the raw ones")
    parser.add_argument("--no-animations", action="store_true",
                        help="leave out the behaviour GIFs (a third of the report's time on few stimuli)")
    parser.add_argument("--test-only", action="store_true",
                        help="the test alone (test_error.json, no sets, figures or GIFs): a checkpoint's numbers, "
                             "on other images with --stimuli")
    args = parser.parse_args(argv)
    # After parsing: --help and a bad flag answer at once, without torch and matplotlib (~2 s).
    from aec_dist.learner import checkpoint
    from aec_dist.learner.networks import make_network
    from aec_dist.report.animations import animate
    from aec_dist.report.curves import training_curves
    from aec_dist.report.figures import draw
    from aec_dist.report.index import write_index
    from aec_dist.report.protocol import claims, policy_probabilities, run_protocol, run_test
    from aec_dist.sim.stimuli import StimulusError, StimulusSet

    try:
        ckpt = checkpoint.load(args.source)
        checkpoint.check_layout(ckpt.layout, make_network(ckpt.config.network).layout, args.source)
        config = ckpt.config.replace(tensorboard=False)
        if args.stimuli is not None:
            StimulusSet(args.stimuli)  # a bad folder fails now, naming the problem
            config = config.replace(stimuli=args.stimuli)
        if args.n_stimuli is not None:
            config = config.replace(eval_stimuli=args.n_stimuli,
                                    eval_large_stimuli=max(args.n_stimuli, args.test_stimuli or config.eval_large_stimuli))
        if args.test_stimuli is not None:
            config = config.replace(eval_large_stimuli=args.test_stimuli)
    except (checkpoint.CheckpointError, StimulusError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = Path(args.source)
    run_dirs = ([source] if source.is_dir() else [source.parent]) + [Path(r) for r in args.runs]
    weights, kind = ckpt.tested_weights(raw=args.weights == "raw")
    sets = "" if args.test_only else f", the sets on {config.eval_stimuli} stimuli"
    print(f"evaluating {source} (version {ckpt.version}, {kind} weights): the test on {config.eval_large_stimuli} "
          f"stimuli{sets} from {config.stimuli or 'the built-in set'}", flush=True)
    if args.test_only:
        test = run_test(config, weights)
        (out / "test_error.json").write_text(json.dumps(test) + "\n")
        _print_test(test, f"wrote {out / 'test_error.json'}")
        return 0
    results = run_protocol(config, weights, config.eval_stimuli)
    curves = training_curves(run_dirs)
    for name, data in [("test_error", results["test_error"]), ("controlled_error_set", results["controlled"]),
                       ("behaviour_set", results["behaviour"]), ("random_weights_controlled_error_set",
                                                                 results["random_controlled"]),
                       ("policy", policy_probabilities(results["controlled"])), ("training_curves", curves),
                       ("claims", claims(results))]:
        (out / f"{name}.json").write_text(json.dumps(data) + "\n")
    figures = draw(results, curves, out)
    if not args.no_animations:
        print("animations", flush=True)
        figures.update(animate(config, weights, out))
    write_index(out, figures, results, curves, f"checkpoint {source}, version {ckpt.version}, {kind} weights")
    _print_test(results["test_error"], f"wrote {len(figures)} figures, their JSON and {out / 'index.html'}")
    return 0


def _print_test(test: dict, wrote: str) -> None:
    print("test error: " + "  ".join(f"{j} {test[j]:.3f}" for j in JOINTS))
    print(wrote)


if __name__ == "__main__":
    sys.exit(main())

"""Launch a distributed, asynchronous training run (SPEC §8).

    python -m aec_dist.launch --workers N [--episodes E] [--reward new|old]
                              [--run-dir DIR] [--resume CKPT] [--address ADDR] ...

Joins a running Ray cluster (`ray start --head` on this machine, or --address) and,
when none runs, starts an embedded local Ray. Creates the parameter server, N simulator
workers (spread over the cluster's nodes) and the evaluators; prints progress; stops
after E episodes with a final evaluation and checkpoint (E = 0: until stopped).
SIGINT/SIGTERM: final checkpoint, then a clean exit. Every flag is a field of
aec_dist.config.Config (see --help). This module parses the flags; aec_dist.run.start
runs the launch (what it runs is in aec_dist/run/).
"""

from __future__ import annotations

import shlex
import sys

from aec_dist.flags import build_parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser("python -m aec_dist.launch", __doc__.strip().splitlines()[0])
    parser.add_argument("--override", action="append", default=[], metavar="FIELD=VALUE",
                        help="with --resume: change a field of the run's definition (recorded in run.json); "
                             "repeatable (docs/operations.md)")
    args = parser.parse_args(argv)
    command = "python -m aec_dist.launch " + shlex.join(sys.argv[1:] if argv is None else argv)
    from aec_dist.run.start import start  # after parsing: --help and a bad flag answer at once, without torch or Ray

    return start(args, command)


if __name__ == "__main__":
    sys.exit(main())

"""The `fidex` command: one entry point, one subcommand per job.

Each subcommand lives in its own module exposing `add_parser(subparsers)`, which registers
its arguments and sets `run(args) -> exit code`.
"""

from __future__ import annotations

import argparse
import logging
import sys

from fidex.tools import (actuate_command, bench_command, calibrate_command, certs_command, demo_command, design_command,
                         estimate_command, intrinsics_command, move_command, printables_command, serve_command,
                         sim_command, smooth_command)
from fidex.tools.parent_watch import exit_with_parent

SUBCOMMANDS = (demo_command, estimate_command, calibrate_command, bench_command, serve_command, actuate_command,
               move_command, sim_command, smooth_command, certs_command, printables_command, intrinsics_command,
               design_command)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fidex",
        description="Robot state from one camera image of a robot wearing a fiducial exoskeleton.",
        epilog="Run `fidex COMMAND --help` for each command's options and examples.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress and solver details to stderr")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in SUBCOMMANDS:
        module.add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    exit_with_parent()
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("fidex: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

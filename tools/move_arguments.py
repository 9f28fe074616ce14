"""The options `fidex move` and `fidex grasp` share: the robot, delta refinement's stopping rule, the
wait for the services, and Zenoh's flags as a commander."""

from __future__ import annotations

import argparse

from fidex.service.zenoh_args import DEFAULT_LISTEN, add_zenoh_arguments


def add_move_arguments(parser: argparse.ArgumentParser, waits_for: str = "readings, states and answers") -> None:
    parser.add_argument("--robot", default="so100", help="robot name (default: %(default)s)")
    parser.add_argument("--tolerance-deg", type=float, default=0.2,
                        help="delta refinement stops within this (default: %(default)s)")
    parser.add_argument("--max-corrections", type=int, default=3, help="refinement steps (default: %(default)s)")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help=f"wait this long for {waits_for} (default: %(default)s)")
    add_zenoh_arguments(parser, listen=(), connect=DEFAULT_LISTEN, identity="commander")


def check_move_arguments(args) -> None:
    """ValueError saying what is wrong with the shared options' values."""
    if args.tolerance_deg <= 0 or args.max_corrections < 0 or args.timeout <= 0:
        raise ValueError("--tolerance-deg and --timeout must be positive, --max-corrections >= 0")

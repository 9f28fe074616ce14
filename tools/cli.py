"""The `fidex` command: one entry point, one subcommand per job.

COMMANDS names each subcommand's module and one-line help. Only the chosen subcommand's module is
imported, since most of them import gtsam, OpenCV, MuJoCo or Zenoh: `fidex --help` lists every
command without loading any of those, and `fidex COMMAND --help` shows that command's options. A
subcommand's module exposes DESCRIPTION and EXAMPLES (its --help's text above and below the
options), `add_arguments(parser)` and `run(args) -> exit code`.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from fidex.tools.parent_watch import exit_with_parent

COMMANDS = {  # name: (module, help), in the order `fidex --help` lists them
    "demo": ("fidex.tools.demo_command",
             "the whole system on the simulated arm: targets reached naive, calibrated and with delta refinement"),
    "estimate": ("fidex.tools.estimate_command", "estimate camera pose, joint angles and encoder offsets from images"),
    "calibrate": ("fidex.tools.calibrate_command",
                  "encoder offsets from one image or a running estimator; optionally into LeRobot's file"),
    "bench": ("fidex.tools.bench_command",
              "benchmark ours against the reference method, encoders alone and the Cramér–Rao bound"),
    "serve": ("fidex.tools.serve_command", "run the estimator daemon: camera in, robot state out on Zenoh"),
    "actuate": ("fidex.tools.actuate_command", "run the actuator: servo readings out and safe commands in on Zenoh"),
    "move": ("fidex.tools.move_command",
             "move the arm to a target with calibration and delta refinement (needs serve + actuate)"),
    "grasp": ("fidex.tools.grasp_command",
              "pick up an object where the estimator sees it: a top-down grasp (needs serve --objects + actuate)"),
    "sim": ("fidex.tools.sim_command", "run the simulated arm as a process: camera frames and a servo bus on Zenoh"),
    "smooth": ("fidex.tools.smooth_command",
               "smooth a recording (video, images or a LeRobot dataset): every frame's state"),
    "certs": ("fidex.tools.certs_command",
              "make a CA and one TLS certificate per process for a secured deployment (--secure DIR)"),
    "printables": ("fidex.tools.printables_command",
                   "board sheets (PDF), mounts (STL, 3MF) and the ChArUco sheet for a robot; objects' solids"),
    "intrinsics": ("fidex.tools.intrinsics_command",
                   "camera intrinsics from views of the ChArUco board (OpenCV and ROS YAML)"),
    "design": ("fidex.tools.design_command", "propose where an arm's boards go (writes an exoskeleton.toml)"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """fidex's parser with every subcommand named, and `command`'s own arguments registered."""
    parser = argparse.ArgumentParser(
        prog="fidex",
        description="Robot state from one camera image of a robot wearing a fiducial exoskeleton.",
        epilog="Run `fidex COMMAND --help` for each command's options and examples.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress and solver details to stderr")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_line) in COMMANDS.items():
        if name != command:
            subparsers.add_parser(name, help=help_line)
            continue
        module = importlib.import_module(module_name)
        subparser = subparsers.add_parser(name, help=help_line, description=module.DESCRIPTION,
                                          epilog=module.EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter)
        module.add_arguments(subparser)
        subparser.set_defaults(run=module.run)
    return parser


def chosen_command(argv: list[str]) -> str | None:
    """The subcommand in argv: its first word that is not an option, since fidex's own options take no value."""
    return next((word for word in argv if not word.startswith("-")), None)


def main(argv: list[str] | None = None) -> int:
    exit_with_parent()
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(chosen_command(argv)).parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.run(args)
    except KeyboardInterrupt:
        print("fidex: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

"""`fidex move`: bring the arm to a target with delta refinement, through the running services."""

from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np
import zenoh

from fidex_graph.model.robots import UnknownRobotError, load_robot
from fidex.service.control import calibrated_goal, move
from fidex.service.move_client import MoveError, StateWatch, ZenohArm, estimator_calibration
from fidex.service.zenoh_args import ZenohConfigError, describe_error, zenoh_config
from fidex.tools.move_arguments import add_move_arguments, check_move_arguments

EXAMPLES = """
examples:
  fidex move '{"shoulder_pan": 0.3, "elbow_flex": 1.2}'          targets in radians (true link angles)
  fidex move --degrees '{"shoulder_pan": 20}' --max-corrections 5

Needs `fidex serve` (estimates and offsets) and `fidex actuate` (the servos) running on the same
Zenoh network. The first move aims the readings at target - offset + play (the estimator's,
whose sides are the motion's: every move arrives from below), approached from below and held
there against the servos' sag; each correction moves that aim by the error the estimator sees.
Joints not named keep their targets.
"""


DESCRIPTION = ("Command a target through the running actuator, look with the running estimator, and "
               "correct by the observed error until within tolerance (the paper's delta refinement).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", help="JSON object {joint: angle}, true link angles (rad, or deg with --degrees)")
    parser.add_argument("--degrees", action="store_true", help="the target is in degrees")
    add_move_arguments(parser)


def run(args) -> int:
    try:
        robot = load_robot(args.robot)
        target = _target(args.target, args.degrees, robot.model.joint_names)
        check_move_arguments(args)
        config = zenoh_config(args)
    except (UnknownRobotError, ValueError, ZenohConfigError) as err:
        print(f"fidex move: {err}", file=sys.stderr)
        return 2
    try:
        with zenoh.open(config) as session:
            arm, watch = ZenohArm(session, robot.name, timeout_s=args.timeout), StateWatch(session, robot.name,
                                                                                            args.timeout)
            try:
                calibration = estimator_calibration(session, robot.name, args.timeout)
                goal = calibrated_goal(robot.model, target, calibration.offsets, calibration.play)
                result = move(arm, watch.capture, watch.estimate, target, goal,
                              tolerance_rad=np.radians(args.tolerance_deg), max_corrections=args.max_corrections)
            finally:
                arm.close()
                watch.close()
    except MoveError as err:
        print(f"fidex move: {err}", file=sys.stderr)
        return 1
    except zenoh.ZError as err:
        print(f"fidex move: {describe_error(err)}", file=sys.stderr)
        return 1
    for index, step in enumerate(result.steps):
        errors = ", ".join(f"{name} {np.degrees(e):+.2f}" for name, e in step.errors.items())
        print(f"{'move' if index == 0 else f'correction {index}'}: max error {np.degrees(step.max_error_rad):.2f} deg"
              f" ({errors})")
    print("within tolerance" if result.converged else "not within tolerance after the corrections allowed")
    return 0 if result.converged else 1


def _target(text: str, degrees: bool, joints: tuple[str, ...]) -> dict[str, float]:
    try:
        target = json.loads(text)
    except json.JSONDecodeError as err:
        raise ValueError(f"target is not JSON: {err.msg}") from None
    except RecursionError:
        raise ValueError("target is not a JSON object {joint: angle}") from None
    if not isinstance(target, dict) or not target:
        raise ValueError("target must be a JSON object {joint: angle}")
    unknown = sorted(set(target) - set(joints))
    if unknown:
        raise ValueError(f"unknown joints {unknown} (the robot has {', '.join(joints)})")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and abs(v) < 1e6 and math.isfinite(v)
               for v in target.values()):  # abs first: an integer beyond a double has no float
        raise ValueError("target angles must be finite numbers")
    return {name: float(np.radians(v) if degrees else v) for name, v in target.items()}

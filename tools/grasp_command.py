"""`fidex grasp NAME`: pick an object up from where the running estimator sees it, through the running actuator."""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np
import zenoh

from fidex_graph.model.grasp_plan import (FINGER_CLEARANCE_M, GraspPlan, UnreachableGraspError, on_the_table,
                                          plan_grasp, upright)
from fidex_graph.model.grasping import GraspError
from fidex_graph.model.objects import load_objects
from fidex_graph.model.robots import UnknownRobotError, load_robot
from fidex.service import protocol
from fidex.service.grasp import Calibration, GraspOutcome, Refinement, carry_out, planning_bounds
from fidex.service.move_client import (MoveError, StateWatch, ZenohArm, estimator_calibration, latest_state,
                                       wait_for_object)
from fidex.service.protocol import ObjectMessage, OffsetsMessage, StateMessage
from fidex.service.zenoh_args import ZenohConfigError, describe_error, zenoh_config
from fidex.tools.move_arguments import add_move_arguments, check_move_arguments

DESCRIPTION = ("Locate an object from the running estimator, plan a top-down grasp, and open, approach, descend, "
               "close and lift through the running actuator with the estimator's calibration.")

EXAMPLES = """
examples:
  fidex grasp puck                   the puck, where `fidex serve --objects puck` sees it
  fidex grasp cube --refine          delta refinement at the grasp pose before the jaw closes

Needs `fidex serve --objects NAME` (the object's pose and the offsets) and `fidex actuate` (the
servos) on the same Zenoh network. Progress goes to stderr, one JSON summary to stdout
(docs/grasp.md). Exit 0: lifted with something between the fingers; 1: not seen, out of reach,
no services, or the jaw closed on nothing; 2: a bad argument.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", help="the object: a name under robots/objects/ or an object.toml's folder")
    parser.add_argument("--refine", action="store_true", help="delta refinement at the grasp pose before closing")
    add_move_arguments(parser, waits_for="the object, a full calibration, readings, states and answers")


def run(args) -> int:
    try:
        robot = load_robot(args.robot)
        specs = load_objects([args.name], robot)
        if len(specs) != 1:
            raise ValueError(f"{args.name!r} names {len(specs)} objects: grasp one at a time")
        spec, = specs
        check_move_arguments(args)
        config = zenoh_config(args)
    except (UnknownRobotError, ValueError, ZenohConfigError) as err:
        print(f"fidex grasp: {err}", file=sys.stderr)
        return 2
    started = time.monotonic()

    def say(line: str) -> None:
        print(f"[{time.monotonic() - started:6.1f} s] {line}", file=sys.stderr)

    try:
        with zenoh.open(config) as session:
            arm, watch = ZenohArm(session, robot.name, timeout_s=args.timeout), StateWatch(session, robot.name,
                                                                                            args.timeout)
            try:
                refine = (np.radians(args.tolerance_deg), args.max_corrections) if args.refine else None
                seen, base_T_object, plan, outcome = grasp(session, arm, watch, robot, spec, say,
                                                           timeout_s=args.timeout, refine=refine)
            finally:
                arm.close()
                watch.close()
    except (UnreachableGraspError, GraspError, MoveError) as err:
        print(f"fidex grasp: {err}", file=sys.stderr)
        return 1
    except zenoh.ZError as err:
        print(f"fidex grasp: {describe_error(err)}", file=sys.stderr)
        return 1
    print(json.dumps(summary(seen, base_T_object, plan, robot.model.joint_names, outcome, time.monotonic() - started)))
    if not outcome.holding:
        print(f"fidex grasp: the jaw closed on nothing (it stopped {outcome.jaw_short_rad:.3f} rad short of its goal):"
              f" {spec.name} was missed", file=sys.stderr)
        return 1
    say(f"holding {spec.name}: the jaw stopped {outcome.jaw_short_rad:.2f} rad short of its goal")
    return 0


def grasp(session: zenoh.Session, arm: ZenohArm, watch: StateWatch, robot, spec, say, *, timeout_s: float,
          refine: tuple[float, int] | None) -> tuple[ObjectMessage, np.ndarray, GraspPlan, GraspOutcome]:
    """See the object, plan, carry the plan out: what was seen, the pose planned for, the plan, the outcome.
    `refine`: delta refinement's (tolerance rad, corrections) at the grasp pose, None for none; each
    wait for the services up to `timeout_s`."""
    seen = wait_for_object(session, robot.name, spec.name, timeout_s, settled_m=SETTLED_SIGMA_M)
    if seen is None:
        raise MoveError(f"object {spec.name} not seen on {protocol.object_key(robot.name, spec.name)} "
                        f"within {timeout_s:g} s")
    sigma_mm = max(seen.translation_sigmas) * 1000
    say(f"object {spec.name} at ({', '.join(f'{v * 1000:.1f}' for v in seen.base_T_object[:3, 3])}) mm "
        f"from {seen.markers} markers, sigma {sigma_mm:.1f} mm" +
        ("" if sigma_mm <= SETTLED_SIGMA_M * 1000 else f" (not settled within {timeout_s:g} s: the most certain seen)"))
    base_T_object = standing(robot, spec, seen, latest_state(session, robot.name, timeout_s), say)
    first = estimator_calibration(session, robot.name, timeout_s)
    answers = iter((first, None))

    def calibrations() -> Calibration:
        # the first answer as it stands; above the object, one that covers every joint
        answer = next(answers) or full_calibration(session, robot.name, robot.model.joint_names, timeout_s)
        say(f"calibration from {answer.frames} image(s): offsets " + ", ".join(
            f"{name} {np.degrees(v):+.2f}" for name, v in answer.offsets.items()) + " deg")
        return Calibration(answer.offsets, answer.play)

    reading = arm.reading()
    start = np.array([reading[name] + first.offsets.get(name, 0.0) for name in robot.model.joint_names])
    plan = plan_grasp(robot, spec, base_T_object, start, *planning_bounds(robot), np.random.default_rng(0))
    say("planned: " + "; ".join(f"{label} " + ", ".join(f"{np.degrees(a):.1f}" for a in angles)
                                for label, angles in plan.poses().items()) + " deg")
    refinement = None if refine is None else Refinement(watch.capture, watch.estimate, *refine)
    outcome = carry_out(arm, plan, robot.model.joint_names, robot.facts.gripper_joint, calibrations, refinement, say)
    return seen, base_T_object, plan, outcome


CALIBRATION_POLL_S = 0.2
# The plan waits for an object pose this certain (every translation sigma): the finger clearance is the
# grasp's margin, and a fresh track's first poses from one small board are 5-20 mm uncertain
# (tests/test_grasp.py, seed 5).
SETTLED_SIGMA_M = FINGER_CLEARANCE_M / 3


def standing(robot, spec, seen: ObjectMessage, state: StateMessage, say) -> np.ndarray:
    """The seen pose (4x4, m) stood upright about its seen boards (grasp_plan.upright) and slid along the
    camera's sight onto robot.toml's mounting plane, where a top-down grasp's object stands
    (grasp_plan.on_the_table); not slid without a camera pose."""
    stood = upright(spec, seen.base_T_object, seen.boards)
    if state.base_T_camera is None:
        return stood
    base_T_object = on_the_table(spec, stood, state.base_T_camera[:3, 3], robot.facts.mounting_plane_z,
                                 np.array(seen.translation_sigmas))
    slide_mm = np.linalg.norm(base_T_object[:3, 3] - stood[:3, 3]) * 1000
    say(f"standing on the table: moved {slide_mm:.1f} mm along the camera's sight" if slide_mm else
        "kept as seen: not standing on the table")
    return base_T_object


def full_calibration(session: zenoh.Session, robot: str, joints: tuple[str, ...], timeout_s: float) -> OffsetsMessage:
    """The estimator's calibration once some image has informed every joint's offset, waiting up to
    timeout_s for it (a fresh estimator's first answers rest on the priors alone: the jaw's can be
    ~0.8 rad off); MoveError naming the joints still missing then."""
    deadline = time.monotonic() + timeout_s
    while True:
        calibration = estimator_calibration(session, robot, timeout_s)
        missing = [name for name in joints if calibration.observed_joints is not None
                   and name not in calibration.observed_joints]
        if not missing:
            return calibration
        if time.monotonic() > deadline:
            raise MoveError(f"the estimator has not calibrated {', '.join(missing)} within {timeout_s:g} s "
                            "(no image showed them yet)")
        time.sleep(CALIBRATION_POLL_S)


def summary(seen: ObjectMessage, base_T_object: np.ndarray, plan: GraspPlan, joint_names: tuple[str, ...], outcome: GraspOutcome,
            seconds: float) -> dict:
    """The JSON summary (docs/grasp.md is its contract): what was seen, planned, aimed at and read."""
    refinement = outcome.refinement
    return {
        "object": plan.object_name,
        "seen": {"base_T_object": np.asarray(seen.base_T_object).tolist(), "stamp": seen.stamp,
                 "markers": seen.markers, "sigmas": {"rotation_rad": list(seen.rotation_sigmas),
                                                     "translation_m": list(seen.translation_sigmas)}},
        "base_T_object": base_T_object.tolist(),
        "base_T_grasp": plan.base_T_grasp.tolist(),
        "width_m": plan.width_m,
        "plan_rad": {label: dict(zip(joint_names, angles.tolist())) for label, angles in plan.poses().items()},
        "goals_rad": outcome.goals,
        "refinement": None if refinement is None else {
            "corrections": len(refinement.steps) - 1, "converged": bool(refinement.converged),
            "max_errors_rad": [float(e) for e in refinement.max_errors_rad]},
        "readings_rad": outcome.readings,
        "jaw_short_rad": outcome.jaw_short_rad,
        "holding": bool(outcome.holding),
        "seconds": seconds,
    }

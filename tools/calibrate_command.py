"""`fidex calibrate`: the encoder offsets (true angle = reading + offset) from one image, or from a
running estimator, and optionally into a LeRobot calibration file."""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import zenoh

from fidex_graph.vision.camera import CameraError, load_camera_yaml
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.vision.images import ImageError, read_image
from fidex_graph.solve.motor_map import SCHEMA as MOTOR_MAP_SCHEMA
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.recordings import RecordingError, read_encoders
from fidex_graph.model.robot_model import RobotModelError
from fidex_graph.model.robots import Robot, UnknownRobotError, load_robot
from fidex.service import protocol
from fidex.service.actuator import SafetyLimits, check_offsets
from fidex.service.actuator.lerobot_calibration import CalibrationError, apply_offsets, load_calibration, save_calibration
from fidex.service.excitation import SweepShape
from fidex.service.move_client import RAMP_SPEED_RAD_S, MoveError, estimator_calibration
from fidex.tools.calibrate_sweep import (SweepFailed, check_sweep_options, progress_printer, sweep_calibration,
                                         sweep_json, sweep_table)
from fidex.service.zenoh_args import DEFAULT_LISTEN, ZenohConfigError, add_zenoh_arguments, describe_error, zenoh_config

EXAMPLES = """
examples:
  fidex calibrate photo.png --camera cam.yaml --encoders readings.json
  fidex calibrate --live                         ask the running `fidex serve` (tcp/127.0.0.1:7447)
  fidex calibrate --live --json
  fidex calibrate --sweep --yes                  move the arm through the sweep: offsets and gear play
  fidex calibrate --sweep --cycles 1 --joints shoulder_pan,wrist_roll --json
  fidex calibrate photo.png --camera cam.yaml --encoders readings.json \\
      --write ~/.cache/huggingface/lerobot/calibration/robots/so_follower/my_arm.json --motor-map signs.json

--encoders is a JSON object {"shoulder_pan": 0.1, ...}: the readings (rad) when the photo was taken,
LeRobot's angles through the robot's fixed map (robot.toml [lerobot]: URDF angle = sign * LeRobot
angle + zero). --write makes the LeRobot file read true angles through that same map: it moves each
chosen joint's homing_offset and range and sets drive_mode by the map's sign (docs/actuator.md).
--motor-map, optional: the motor_map.json `fidex smooth` writes from a LeRobot recording of the arm
(docs/smooth.md), or a JSON object of +1 or -1 per joint, measured on this arm (its servo turning
with or against the URDF axis); a joint that turns against the robot's map is not written, as no
calibration value turns LeRobot's degrees around. Only joints the image observed, with a sigma
under --max-sigma and an offset the actuator accepts are written; the old file is kept as
<file>.bak.

--sweep moves the arm, one joint at a time, up and down across --share of its working range
(robot.toml), resting at --levels angles each way, and solves the offsets and the gear play
(true = reading + offset - play * side) from every rest at once (the batch of `fidex smooth`).
It needs `fidex actuate` (the commands go through its safety envelope; without a running
`fidex serve` start it with --no-estimator) and a camera on Zenoh (`fidex sim`, or any camera
publishing fidex/<robot>/camera/image). The arm must start where the camera sees its boards;
it ends where it started. Tested with every program a client of one Zenoh router, as `fidex demo`
runs them; with --secure, add --identity commander (an observer may not command). How long a
sweep must be, measured: docs/calibration.md.
"""


SWEEP = SweepShape()  # the defaults


class CalibrateError(ValueError):
    """A bad input or a refused write: one line for the user."""


class LiveError(CalibrateError):
    """The estimator could not be reached or could not answer."""


@dataclass(frozen=True)
class JointOffset:
    joint: str
    offset_rad: float  # true angle = reading + offset
    sigma_rad: float  # 1 sigma
    observed: bool | None  # whether the image pins the joint down; None: the source does not say


DESCRIPTION = ("Estimate each encoder's offset (true angle = reading + offset) with its sigma, from one image "
               "with the encoder readings taken with it, by asking a running `fidex serve` (--live), or by "
               "moving the arm through a calibration sweep (--sweep), which estimates the gears' play too.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("image", nargs="?", type=Path, help="image file (PNG, JPEG, ...); not with --live")
    parser.add_argument("--camera", type=Path, help="OpenCV calibration YAML of the image's camera")
    parser.add_argument("--encoders", type=Path, help="JSON object of the encoder readings (rad) at the image")
    parser.add_argument("--live", action="store_true", help="query fidex/<robot>/calibrate on Zenoh instead")
    parser.add_argument("--sweep", action="store_true",
                        help="move the arm through the calibration sweep (needs `fidex actuate` and a Zenoh camera)")
    sweep = parser.add_argument_group("the sweep (--sweep)")
    sweep.add_argument("--cycles", type=int, default=SWEEP.cycles,
                       help="times over every joint (default: %(default)s, docs/calibration.md)")
    sweep.add_argument("--levels", type=int, default=SWEEP.levels, help="rest angles each way per joint (default: %(default)s)")
    sweep.add_argument("--share", type=float, default=SWEEP.share,
                       help="of each joint's working range to sweep, less where the boards would turn away "
                            "(default: %(default)s)")
    sweep.add_argument("--frames-per-stop", type=int, default=SWEEP.frames_per_stop, help="frames looked at per rest (default: %(default)s)")
    sweep.add_argument("--joints", metavar="A,B", help="the joints to sweep (default: all)")
    sweep.add_argument("--speed", type=float, default=RAMP_SPEED_RAD_S, metavar="RAD_S",
                       help="how fast the arm moves between rests (default: %(default)s rad/s)")
    parser.add_argument("--timeout", type=float, default=5.0, metavar="S",
                        help="how long --live or --sweep waits for an answer (default: %(default)s s)")
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--write", type=Path, metavar="CALIBRATION.json",
                        help="apply the offsets to this LeRobot calibration file, through robot.toml's "
                             "[lerobot] map")
    parser.add_argument("--motor-map", type=Path, metavar="MAP.json",
                        help="fidex smooth's motor_map.json, or per joint +1 or -1 measured on this arm: "
                             "joints turning against the robot's [lerobot] map are not written")
    parser.add_argument("--max-sigma", type=float, default=1.0, metavar="DEG",
                        help="write only offsets known better than this (default: %(default)s deg)")
    parser.add_argument("--yes", action="store_true",
                        help="move (--sweep) or write without asking (required when stdin is no TTY)")
    add_zenoh_arguments(parser, listen=(), connect=DEFAULT_LISTEN, identity="observer")


def run(args) -> int:
    try:
        robot = load_robot(args.robot)
        _check_options(args)
        if args.sweep:
            return _run_sweep(args, robot)
        offsets = live_offsets(args, robot) if args.live else image_offsets(args, robot)
    except (CalibrateError, RecordingError, UnknownRobotError, SpecError, RobotModelError, CameraError,
            ZenohConfigError) as err:
        print(f"fidex calibrate: {err}", file=sys.stderr)
        return 1 if isinstance(err, LiveError) else 2
    print(_json(offsets) if args.json else _table(offsets))
    return _write_if_asked(args, robot, offsets)


def _run_sweep(args, robot: Robot) -> int:
    try:
        joints = check_sweep_options(args, robot)
        zenoh_config(args)
    except ValueError as err:  # ZenohConfigError included
        raise CalibrateError(str(err)) from None
    _confirm(args, f"--sweep moves {', '.join(joints)} across {args.share:.0%} of their range")
    try:
        result = sweep_calibration(args, robot, joints, progress_printer())
    except SweepFailed as err:
        print(f"fidex calibrate: {err}", file=sys.stderr)
        return 1
    print(json.dumps(sweep_json(result)) if args.json else sweep_table(result))
    c = result.calibration
    offsets = [JointOffset(name, float(c.offsets[j]), float(c.offset_sigmas[j]), None)
               for j, name in enumerate(result.joints)]
    return _write_if_asked(args, robot, offsets)


def _write_if_asked(args, robot: Robot, offsets: list[JointOffset]) -> int:
    if args.write is None:
        return 0
    try:
        write_offsets(args, robot, offsets)
    except (CalibrateError, CalibrationError) as err:
        print(f"fidex calibrate: {err}", file=sys.stderr)
        return 1
    return 0


def _check_options(args) -> None:
    if args.live and args.sweep:
        raise CalibrateError("choose one of --live and --sweep")
    if (args.live or args.sweep) and (args.image or args.camera or args.encoders):
        raise CalibrateError(f"{'--live asks the estimator' if args.live else '--sweep looks with the Zenoh camera'}"
                             ": drop the image, --camera and --encoders")
    if not (args.live or args.sweep) and not (args.image and args.camera and args.encoders):
        raise CalibrateError("give an image with --camera CAMERA.yaml and --encoders READINGS.json, --live or --sweep")
    if not args.timeout > 0:
        raise CalibrateError("--timeout must be > 0 s")
    if not args.max_sigma > 0:
        raise CalibrateError("--max-sigma must be > 0 degrees")
    if args.motor_map is not None and args.write is None:
        raise CalibrateError("--motor-map only checks what --write writes: give --write CALIBRATION.json too")


# ------------------------------------------------------------------ sources of offsets


def image_offsets(args, robot: Robot) -> list[JointOffset]:
    """The offsets FramePipeline estimates from one image and its encoder readings."""
    camera = load_camera_yaml(args.camera)
    readings = read_encoders(args.encoders, 1)[0]
    if set(readings) != set(robot.model.joint_names):
        raise CalibrateError(f"{args.encoders} names {sorted(readings)}; {robot.name} has "
                             f"{sorted(robot.model.joint_names)}")
    try:
        image = read_image(args.image)
    except ImageError as err:
        raise CalibrateError(str(err)) from None
    estimate = FramePipeline(robot, camera, EstimatorConfig.for_robot(robot)).process(image, readings).estimate
    if estimate.offsets is None:
        raise CalibrateError(f"{args.image}: no estimate ({estimate.status}: {'; '.join(estimate.reasons)})")
    return [JointOffset(name, estimate.offsets[name], estimate.offset_sigmas[name],
                        name not in estimate.unobserved_joints) for name in robot.model.joint_names]


def live_offsets(args, robot: Robot) -> list[JointOffset]:
    """The offsets a running estimator replies with on fidex/<robot>/calibrate."""
    key = protocol.calibrate_key(robot.name)
    try:
        with zenoh.open(zenoh_config(args)) as session:
            message = estimator_calibration(session, robot.name, args.timeout)
    except zenoh.ZError as err:
        raise LiveError(f"cannot open the Zenoh session: {describe_error(err)}") from None
    except MoveError as err:
        raise LiveError(str(err)) from None
    if set(message.offsets) != set(robot.model.joint_names) or set(message.offset_sigmas) != set(message.offsets):
        raise LiveError(f"the reply on {key} names joints {sorted(message.offsets)}; {robot.name} has "
                        f"{sorted(robot.model.joint_names)}")
    observed = None if message.observed_joints is None else set(message.observed_joints)
    return [JointOffset(name, message.offsets[name], message.offset_sigmas[name],
                        None if observed is None else name in observed) for name in robot.model.joint_names]


# ------------------------------------------------------------------ output


def _table(offsets: list[JointOffset]) -> str:
    lines = [f"{'joint':<14}{'offset_deg':>11}{'sigma_deg':>10}  observed"]
    for row in offsets:
        seen = "n/a" if row.observed is None else ("yes" if row.observed else "no")
        lines.append(f"{row.joint:<14}{math.degrees(row.offset_rad):>+11.3f}{math.degrees(row.sigma_rad):>10.3f}  "
                     f"{seen}")
    return "\n".join(lines)


def _json(offsets: list[JointOffset]) -> str:
    return json.dumps({"offsets_rad": {r.joint: r.offset_rad for r in offsets},
                       "offset_sigmas_rad": {r.joint: r.sigma_rad for r in offsets},
                       "observed": {r.joint: r.observed for r in offsets}})


# ------------------------------------------------------------------ writing LeRobot's file


def read_motor_map(path: Path, robot: Robot) -> dict[str, int]:
    """Per joint +1 or -1: from `fidex smooth`'s motor_map.json (fidex.motor_map/1, the sign of each
    joint's scale) or from a JSON object of joints to +1 or -1; CalibrateError for anything else."""
    try:
        data = json.loads(path.read_text())
    except OSError as err:
        raise CalibrateError(f"cannot read motor map {path}: {err.strerror}") from None
    except json.JSONDecodeError as err:
        raise CalibrateError(f"{path}: not valid JSON ({err.msg}, line {err.lineno})") from None
    except (ValueError, RecursionError):  # undecodable text, integers of thousands of digits, deep nesting
        raise CalibrateError(f"{path}: not a JSON object of joints to +1 or -1") from None
    if isinstance(data, dict) and data.get("schema") == MOTOR_MAP_SCHEMA:
        return _signs_of_map(path, data, robot)
    if not isinstance(data, dict) or not all(name in robot.model.joint_names and sign in (1, -1)
                                             and not isinstance(sign, bool) for name, sign in data.items()):
        raise CalibrateError(f"{path}: expected an object of {robot.name}'s joints to +1 or -1, or a "
                             f"{MOTOR_MAP_SCHEMA} file")
    return data


def _signs_of_map(path: Path, data: dict, robot: Robot) -> dict[str, int]:
    joints = data.get("joints")
    if not isinstance(joints, dict) or not all(
            name in robot.model.joint_names and isinstance(entry, dict) and _number(entry.get("scale"))
            and entry["scale"] != 0 for name, entry in joints.items()):
        raise CalibrateError(f"{path}: {MOTOR_MAP_SCHEMA} needs `joints`, {robot.name}'s joints each with a "
                             f"non-zero `scale`")
    return {name: 1 if entry["scale"] > 0 else -1 for name, entry in joints.items()}


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def writable(offsets: list[JointOffset], signs: dict[str, int], measured: dict[str, int] | None,
             limits: SafetyLimits, max_sigma_rad: float) -> tuple[dict[str, float], list[str]]:
    """The offsets (rad) fit to write, and why each other joint is left alone. `signs` are the
    robot's fixed map's, `measured` a motor map's of this arm (None: not measured)."""
    accepted = check_offsets({r.joint: r.offset_rad for r in offsets}, limits).accepted
    chosen, skipped = {}, []
    for row in offsets:
        if row.observed is False:
            skipped.append(f"{row.joint}: not observed")
        elif row.sigma_rad > max_sigma_rad:
            skipped.append(f"{row.joint}: sigma {math.degrees(row.sigma_rad):.2f} deg above "
                           f"{math.degrees(max_sigma_rad):.2f}")
        elif measured is not None and measured.get(row.joint) != signs[row.joint]:
            skipped.append(f"{row.joint}: " + ("its servo turns against the robot's LeRobot map: no calibration "
                                               "value turns LeRobot's degrees around"
                                               if row.joint in measured else "not in the motor map"))
        elif row.joint not in accepted:
            skipped.append(f"{row.joint}: offset {math.degrees(row.offset_rad):+.2f} deg beyond the actuator's bound")
        else:
            chosen[row.joint] = row.offset_rad
    return chosen, skipped


def _confirm(args, what: str, refused: str = "not confirmed") -> None:
    """Ask on a terminal; without one, --yes must have been given (CalibrateError otherwise)."""
    if args.yes:
        return
    if not sys.stdin.isatty():
        raise CalibrateError(f"{what}: pass --yes when stdin is not a terminal")
    print(f"{what}. Go on? [y/N] ", end="", file=sys.stderr, flush=True)
    if sys.stdin.readline().strip().lower() not in ("y", "yes"):
        raise CalibrateError(refused)


def write_offsets(args, robot: Robot, offsets: list[JointOffset]) -> None:
    if robot.facts.lerobot_map is None:
        raise CalibrateError(f"{robot.name}'s robot.toml has no [lerobot] map from LeRobot's angles to the URDF's: "
                             "--write cannot know what the file's degrees mean")
    signs = {name: joint.sign for name, joint in robot.facts.lerobot_map.items()}
    measured = None if args.motor_map is None else read_motor_map(args.motor_map, robot)
    chosen, skipped = writable(offsets, signs, measured, SafetyLimits.from_robot(robot), math.radians(args.max_sigma))
    for reason in skipped:
        print(f"not writing {reason}", file=sys.stderr)
    if not chosen:
        raise CalibrateError(f"no offset fit to write into {args.write}")
    updated = apply_offsets(load_calibration(args.write), chosen, signs)
    _confirm(args, f"--write changes the calibration file: write offsets for {', '.join(chosen)} into {args.write}",
             refused="not written")
    backup = save_calibration(updated, args.write)
    print(f"wrote {', '.join(chosen)} into {args.write}" + (f" (old file kept as {backup})" if backup else ""),
          file=sys.stderr)

"""`fidex calibrate --sweep`: move the arm through the excitation sweep with the running actuator,
look at each rest with the Zenoh camera, and solve the offsets and the gear play from it all.

The arm moves as `fidex move` moves it (fidex.service.move_client.ZenohArm), so the actuator's
safety envelope bounds every command; the frames come from `fidex/<robot>/camera/image` (`fidex
sim`, or any camera publishing there). The camera's pose, which the sweep needs to keep the
boards in view, comes from the first frame, solved alone with the readings taken with it.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass

import zenoh

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.reading_model import ReadingModel
from fidex_graph.model.robots import Robot
from fidex_graph.solve.pipeline import FramePipeline
from fidex.service.excitation import ExcitationError, Stop, SweepShape
from fidex.service.frame_sources import SourceError, camera_info
from fidex.service.move_client import FrameWatch, MoveError, ZenohArm
from fidex.service.sweep import SweepError, plan_sweep, run_sweep, solve_sweep
from fidex.service.zenoh_args import describe_error, zenoh_config

# The arm's reading may rest this far from a stop's target and still be there: a loaded servo rests
# ~0.04 rad short of its goal (docs/actuator.md). Farther means the commands did not get through.
REACHED_RAD = 0.1
MAX_SPEED_RAD_S = 1.0  # under the actuator's 1.5 rad/s, so the servos keep up with the stream


class SweepFailed(RuntimeError):
    """The services did not answer, or the sweep could not be solved: one line for the user."""


@dataclass(frozen=True)
class SweepCalibration:
    joints: tuple[str, ...]
    calibration: ReadingModel  # offsets and play with their sigmas (rad), model joint order
    frames: int
    seconds: float  # wall time of the sweep, moving and looking


def check_sweep_options(args, robot: Robot) -> list[str]:
    """The joints to sweep; ValueError for options out of range."""
    if args.cycles < 1 or args.levels < 2 or args.frames_per_stop < 1:
        raise ValueError("--cycles and --frames-per-stop must be >= 1, --levels >= 2")
    if not 0 < args.share <= 1:
        raise ValueError("--share must be in (0, 1]")
    if not 0 < args.speed <= MAX_SPEED_RAD_S:
        raise ValueError(f"--speed must be in (0, {MAX_SPEED_RAD_S:g}] rad/s")
    names = robot.model.joint_names
    joints = names if args.joints is None else [j.strip() for j in args.joints.split(",") if j.strip()]
    unknown = sorted(set(joints) - set(names))
    if unknown or not joints:
        raise ValueError(f"--joints: unknown {unknown} (the robot has {', '.join(names)})" if unknown
                         else "--joints names no joint")
    return [name for name in names if name in joints]  # model order: the phases run base to tip


def sweep_calibration(args, robot: Robot, joints: list[str], say) -> SweepCalibration:
    """Run the sweep over Zenoh and solve it; SweepFailed (one line) when anything is missing."""
    try:
        with zenoh.open(zenoh_config(args)) as session:
            return _sweep(args, robot, joints, session, say)
    except zenoh.ZError as err:
        raise SweepFailed(f"cannot open the Zenoh session: {describe_error(err)}") from None
    except (MoveError, SourceError, SweepError, ExcitationError) as err:
        raise SweepFailed(str(err)) from None


def _sweep(args, robot: Robot, joints: list[str], session: zenoh.Session, say) -> SweepCalibration:
    names = robot.model.joint_names
    deadline = time.monotonic() + args.timeout
    while (camera := camera_info(session, robot.name, min(1.0, args.timeout))) is None and \
            time.monotonic() < deadline:  # a camera still starting has no route yet: get() returns at once
        time.sleep(0.2)
    if camera is None:
        raise SweepFailed(f"no camera answered on fidex/{robot.name}/camera/info within {args.timeout:g} s "
                          "(is `fidex sim` or a Zenoh camera running?)")
    arm = ZenohArm(session, robot.name, timeout_s=args.timeout, speed_rad_s=args.speed)
    frames_in = FrameWatch(session, robot.name, args.timeout)
    try:
        start = arm.reading()
        image, _ = frames_in.after(time.time())[0]
        first = FramePipeline(robot, camera, EstimatorConfig.for_robot(robot)).process(image, start).estimate
        if first.base_T_camera is None:
            raise SweepFailed(f"the first frame places no camera ({first.status}: {'; '.join(first.reasons)}): "
                              "is the arm in view with its base board?")
        stops = plan_sweep(robot, camera, first.base_T_camera, start,
                           SweepShape(args.cycles, args.levels, args.share, args.frames_per_stop), joints)
        say(f"sweeping {', '.join(joints)}: {len(stops)} stops, {sum(s.capture for s in stops)} to look at")
        began = time.monotonic()
        checked = _CheckedArm(arm)

        def moved(done: int, total: int, stop: Stop) -> None:
            if stop.capture:
                say(f"stop {done}/{total}: {stop.joint} {'up' if stop.direction > 0 else 'down'} to "
                    f"{math.degrees(stop.targets[stop.joint]):+.1f} deg")

        frames = run_sweep(checked, lambda count: frames_in.after(time.time(), count), stops, names,
                           args.frames_per_stop, moved)
        seconds = time.monotonic() - began
        arm.command(start)  # back where the user left it
        arm.settle()
    finally:
        arm.close()
        frames_in.close()
    say(f"solving {len(frames)} frames")
    tenth = max(1, len(frames) // 10)
    calibration = solve_sweep(robot, camera, frames, progress=lambda done, total: say(
        f"tracked {done}/{total} frames") if done % tenth == 0 else None)[0]
    return SweepCalibration(tuple(names), calibration, len(frames), seconds)


class _CheckedArm:
    """The ZenohArm of the sweep, refusing to look at a stop the arm did not reach (a holding
    actuator takes no commands, and its readings stand still as if at rest)."""

    def __init__(self, arm: ZenohArm):
        self._arm, self._targets = arm, {}

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        self._targets = dict(targets)
        return self._arm.command(targets)

    def settle(self) -> None:
        rested = self._arm.settle()
        reading = self._arm.reading()
        off = {name: reading[name] - target for name, target in self._targets.items()
               if abs(reading[name] - target) > REACHED_RAD}
        if off or not rested:
            detail = ", ".join(f"{n} {math.degrees(e):+.1f} deg off" for n, e in off.items()) or "still moving"
            raise SweepFailed(f"the arm did not reach a stop of the sweep ({detail}): is `fidex actuate` holding? "
                              "(its log says why; without `fidex serve` it needs --no-estimator)")

    def reading(self) -> dict[str, float]:
        return self._arm.reading()


def sweep_table(result: SweepCalibration) -> str:
    c = result.calibration
    lines = [f"{'joint':<14}{'offset_deg':>11}{'sigma_deg':>10}{'play_deg':>10}{'sigma_deg':>10}"]
    for j, name in enumerate(result.joints):
        lines.append(f"{name:<14}{math.degrees(c.offsets[j]):>+11.3f}{math.degrees(c.offset_sigmas[j]):>10.3f}"
                     f"{math.degrees(c.play[j]):>10.3f}{math.degrees(c.play_sigmas[j]):>10.3f}")
    return "\n".join(lines) + f"\n({result.frames} frames at rest, {result.seconds:.0f} s of sweep)"


def sweep_json(result: SweepCalibration) -> dict:
    c = result.calibration
    per_joint = lambda values: {name: float(v) for name, v in zip(result.joints, values)}  # noqa: E731
    return {"offsets_rad": per_joint(c.offsets), "offset_sigmas_rad": per_joint(c.offset_sigmas),
            "play_rad": per_joint(c.play), "play_sigmas_rad": per_joint(c.play_sigmas),
            "frames": result.frames, "sweep_s": result.seconds}


def progress_printer():
    started = time.monotonic()

    def say(line: str) -> None:
        print(f"[{time.monotonic() - started:6.1f} s] {line}", file=sys.stderr, flush=True)

    return say


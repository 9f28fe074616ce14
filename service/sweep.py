"""The calibration sweep: drive the arm through fidex.service.excitation's stops, look at each one
at rest, and solve the encoder offsets and the gear play from every frame at once.

Only frames at rest are kept: a reading and an image of a moving arm are taken milliseconds
apart, which at the sweep's 0.5 rad/s is tenths of a degree, more than the sweep is after. At
rest the reading is the one the servo holds, and the side of the play each joint rests on is
told by the rests' own order (each stop is reached from a known side), which is how the batch
reads it (fidex_graph.graph.reading_model.play_sides).

The arm is any plant with `command`, `settle` and `reading` (fidex.service.move_client.ZenohArm
over Zenoh, or a simulated world stepped in process); `look(count)` returns that many
(image, stamp) pairs captured after it was called.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.reading_model import UNKNOWN, ReadingModel, gravity_sides
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import Scene, facing_boards, is_above_mount
from fidex_graph.solve.smoothing import EpisodeSmoother, SmoothingOptions
from fidex_graph.vision.camera import CameraIntrinsics
from fidex.service.excitation import Stop, SweepShape, excitation_stops


# The targets are readings (true - offset) and the offsets are what the sweep is after: the bounds keep
# this much inside the working range, several times an arm joint's few degrees of miscalibration.
OFFSET_ROOM_RAD = 0.1


class SweepError(RuntimeError):
    """The sweep could not run or could not be solved: one line for the user."""


class SweepArm(Protocol):
    def command(self, targets: dict[str, float]) -> dict[str, float]: ...

    def settle(self) -> object: ...

    def reading(self) -> dict[str, float]: ...


@dataclass(frozen=True)
class SweepFrame:
    image: np.ndarray  # BGR
    stamp: float  # s, when it was captured
    readings: np.ndarray  # (n,) rad, calibrated frame, model joint order, at rest


def sweep_bounds(robot: Robot) -> tuple[dict[str, float], dict[str, float]]:
    """The lowest and highest target (rad, calibrated frame) per joint: robot.toml's working range,
    within the URDF's limits, OFFSET_ROOM_RAD inside."""
    names = robot.model.joint_names
    lower = np.maximum(robot.facts.working_lower_rad, robot.model.lower) + OFFSET_ROOM_RAD
    upper = np.minimum(robot.facts.working_upper_rad, robot.model.upper) - OFFSET_ROOM_RAD
    return dict(zip(names, lower.tolist())), dict(zip(names, upper.tolist()))


def plan_sweep(robot: Robot, camera: CameraIntrinsics, base_T_camera: np.ndarray, start: dict[str, float],
               shape: SweepShape, joints: Sequence[str] | None = None, *, balance: bool = True,
               sweepable_only: bool = False) -> list[Stop]:
    """The stops of a sweep of `shape` from `start` (rad, calibrated frame) over `joints` (default: all),
    within sweep_bounds, the view kept from `base_T_camera` (view_keeper), each loaded joint's span
    centred on its balance (balance_centres) where that keeps the view and `balance` is set.
    `sweepable_only` leaves out the joints no span keeps in view (none left: no stops) instead of
    raising ExcitationError."""
    lower, upper = sweep_bounds(robot)
    return excitation_stops(start, lower, upper, robot.model.joint_names if joints is None else list(joints),
                            share=shape.share, levels=shape.levels, cycles=shape.cycles,
                            keeps_view=view_keeper(robot, camera, base_T_camera, start),
                            centres=balance_centres(robot, start) if balance else None,
                            skip_unsweepable=sweepable_only)


def run_sweep(arm: SweepArm, look: Callable[[int], list[tuple[np.ndarray, float]]], stops: Sequence[Stop],
              joint_names: Sequence[str], frames_per_stop: int = 2,
              progress: Callable[[int, int, Stop], None] | None = None) -> list[SweepFrame]:
    """`frames_per_stop` frames of the arm at rest where it starts, then every stop commanded and
    settled in order, with as many frames at each capturing stop. The start's frames make the sweep
    cover at least what one image of the start shows: a joint the sweep cannot move with the view
    kept, or a sweep of no stops, keeps what that image gives."""

    def look_at_rest() -> list[SweepFrame]:
        reading = arm.reading()
        readings = np.array([reading[name] for name in joint_names], float)
        return [SweepFrame(image, stamp, readings) for image, stamp in look(frames_per_stop)]

    frames = look_at_rest()
    for index, stop in enumerate(stops):
        arm.command(stop.targets)
        arm.settle()
        if stop.capture:
            frames += look_at_rest()
        if progress is not None:
            progress(index + 1, len(stops), stop)
    return frames


def solve_sweep(robot: Robot, camera: CameraIntrinsics, frames: Sequence[SweepFrame],
                checkpoints: Sequence[int] | None = None, config: EstimatorConfig | None = None,
                progress: Callable[[int, int], None] | None = None) -> list[ReadingModel]:
    """The reading model (offsets and play with their sigmas, rad) from the first `n` frames for each
    `n` of `checkpoints` (default: all of them), through fidex smooth's EpisodeSmoother: the causal
    pass once over the frames, the batch solve at each checkpoint."""
    checkpoints = [len(frames)] if checkpoints is None else sorted(checkpoints)
    if not frames or checkpoints[0] < 1 or checkpoints[-1] > len(frames):
        raise SweepError(f"checkpoints {checkpoints} do not fit {len(frames)} frames")
    smoother = EpisodeSmoother(robot, camera, (camera.width, camera.height), SmoothingOptions(reading_units="rad"),
                               config if config is not None else EstimatorConfig.for_robot(robot))
    solved = []
    for count, frame in enumerate(frames, 1):
        smoother.add(frame.image, frame.stamp, frame.readings)
        if progress is not None:
            progress(count, len(frames))
        while checkpoints[len(solved):] and checkpoints[len(solved)] == count:
            calibration = smoother.finish().calibration
            if calibration is None:
                raise SweepError(f"no board was tracked in the sweep's first {count} frames: is the arm in view?")
            solved.append(calibration)
    return solved


BALANCE_SCAN = 181  # angles tried per joint for where its load's torque turns over


def balance_centres(robot: Robot, start: dict[str, float]) -> dict[str, float]:
    """Per joint that gravity loads, the angle (rad) at which its load's torque turns over with the
    other joints at `start` (rad; the few degrees of miscalibration move it little): the middle of
    the one band inside its sweep bounds where reading_model.gravity_sides knows no side between a
    side and the other. Joints with no such band, or more than one, are left out."""
    names = robot.model.joint_names
    lower, upper = sweep_bounds(robot)
    pose = np.array([start[n] for n in names], float)
    centres = {}
    for j, name in enumerate(names):
        grid = np.linspace(lower[name], upper[name], BALANCE_SCAN)
        angles = np.tile(pose, (len(grid), 1))
        angles[:, j] = grid
        sides = gravity_sides(robot.model, angles)[:, j]
        known = np.flatnonzero(sides != UNKNOWN)
        turns = [k for k in range(len(known) - 1) if sides[known[k]] != sides[known[k + 1]]]
        if len(turns) == 1:
            k = turns[0]
            centres[name] = float((grid[known[k]] + grid[known[k + 1]]) / 2)
    return centres


def view_keeper(robot: Robot, camera: CameraIntrinsics, base_T_camera: np.ndarray,
                start: dict[str, float], min_boards: int = 3) -> Callable[[dict[str, float]], bool]:
    """A `keeps_view` for excitation_stops: the arm above its mount, and facing the camera all but one
    of the boards it faces at `start` (rad), and at least `min_boards` of them. Angles are taken as
    true angles: the offsets being calibrated are a few degrees, which moves a board little."""
    names = robot.model.joint_names

    def facing(pose: dict[str, float]) -> set[str]:
        return set(facing_boards(robot, Scene(np.array([pose[n] for n in names]), base_T_camera, camera)))

    seen = facing(start)
    needed = max(min(min_boards, len(seen)), len(seen) - 1)

    def keeps_view(pose: dict[str, float]) -> bool:
        angles = np.array([pose[n] for n in names])
        return is_above_mount(robot, angles) and len(facing(pose) & seen) >= needed

    return keeps_view

"""Corner-level synthetic recordings: a trajectory seen by a camera as projected corners plus noise.

Fast (no rendering) and exactly the trackers' measurement model, so a recording of any length
can check what they recover against the truth. The servos are modelled as in
fidex_graph.graph.reading_model: reading = quantise(angle + play * side) - offset, where the side
the link rests on follows the sign of its velocity and stays put while the joint is still; a
negative play makes readings that lag the link instead of leading it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fidex_graph.vision.board_observation import BoardObservation, group_by_board
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.detection import MarkerDetection
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import TICKS_PER_TURN, Scene, project_corners
from fidex_graph.synthetic.trajectories import Trajectory

STILL_RAD_S = 1e-3  # a joint slower than this keeps the side its play rests on


@dataclass(frozen=True)
class RecordedFrame:
    stamp: float  # s
    observations: list[BoardObservation]
    readings: dict[str, float] | None  # rad, true = reading + offset - play * side
    true_angles: np.ndarray  # (n,) rad
    true_base_T_camera: np.ndarray  # 4x4, m
    sides: np.ndarray  # (n,) +1 / -1: the stop each link rests on


@dataclass(frozen=True)
class CornerRecording:
    camera: CameraIntrinsics
    frames: list[RecordedFrame]
    offsets: np.ndarray  # (n,) rad
    play: np.ndarray  # (n,) rad, signed as in fidex_graph.graph.reading_model: |play| half the free travel
    hidden: dict[str, tuple[float, float]] = field(default_factory=dict)  # board -> covered from, to (s)


def play_sides(velocities: np.ndarray, first: np.ndarray | None = None) -> np.ndarray:
    """+1 / -1 per frame and joint (T, n): the sign of the velocity, kept while a joint is still."""
    sides = np.empty_like(velocities)
    current = np.ones(velocities.shape[1]) if first is None else np.asarray(first, float)
    for t, velocity in enumerate(velocities):
        moving = np.abs(velocity) > STILL_RAD_S
        current = np.where(moving, np.sign(velocity), current)
        sides[t] = current
    return sides


def corner_recording(robot: Robot, trajectory: Trajectory, scene: Scene, rng: np.random.Generator, *,
                     noise_px: float = 0.0, offsets: np.ndarray | None = None, play: np.ndarray | None = None,
                     quantise: bool = True, readings: bool = True,
                     hidden: dict[str, tuple[float, float]] | None = None,
                     bump: tuple[float, np.ndarray] | None = None) -> CornerRecording:
    """The trajectory seen from `scene`'s camera (its angles ignored).

    `offsets` and `play` (n,) rad default to zero; `hidden` covers boards over time spans (s);
    `bump` = (time s, camera_T_bumped 4x4) moves the camera by that transform from then on.
    """
    n = len(robot.model.joints)
    offsets = np.zeros(n) if offsets is None else np.asarray(offsets, float)
    play = np.zeros(n) if play is None else np.asarray(play, float)
    hidden = dict(hidden or {})
    tick = 2 * np.pi / TICKS_PER_TURN
    sides = play_sides(trajectory.velocities)
    frames = []
    for stamp, angles, side in zip(trajectory.stamps, trajectory.angles, sides):
        base_T_camera = scene.base_T_camera if bump is None or stamp < bump[0] else scene.base_T_camera @ bump[1]
        covered = tuple(name for name, (start, end) in hidden.items() if start <= stamp < end)
        seen = Scene(angles, base_T_camera, scene.camera, covered)
        observations = corner_observations(robot, seen, rng, noise_px)
        motor = angles + play * side
        raw = np.round(motor / tick) * tick if quantise else motor
        frames.append(RecordedFrame(float(stamp), observations,
                                    dict(zip(robot.model.joint_names, (raw - offsets).tolist())) if readings else None,
                                    angles.copy(), base_T_camera.copy(), side.copy()))
    return CornerRecording(scene.camera, frames, offsets, play, hidden)


def corner_observations(robot: Robot, scene: Scene, rng: np.random.Generator, noise_px: float) -> list[BoardObservation]:
    """What a perfect detector reports of `scene`: every visible marker's projected corners
    (project_corners) plus Gaussian noise of `noise_px` (px; none drawn when 0), grouped by board."""
    detections = [MarkerDetection(i, c + rng.normal(scale=noise_px, size=c.shape) if noise_px else c)
                  for i, c in project_corners(robot, scene).items()]
    return group_by_board(robot.spec, detections, scene.camera)

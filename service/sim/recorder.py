"""Recordings of the simulated arm: a trajectory driven through the servos, seen by the camera.

The arm follows a fidex_graph.synthetic.trajectories.Trajectory the way a calibrated user would send it
(target = intended angle - true offset) with the servos' play, yield and quantised encoders
acting; frames are rendered at a fixed rate of simulated time. Boards can be covered for a
stretch (a flat patch drawn over them, as a hand or a sticker would hide them) and the camera
bumped once. Each frame carries the truth beside what a camera and the servos would give.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import cv2
import numpy as np

from fidex_graph.vision.projection import project
from fidex_graph.synthetic.trajectories import Trajectory
from fidex_graph.model.transforms import invert, transform_points
from fidex.service.sim.world import SimWorld

COMMAND_RATE_HZ = 120.0  # targets sent this often between frames
COVER_MARGIN = 0.15  # a cover reaches this share of the board's size beyond its outline
COVER_BGR = (112, 139, 178)  # a hand's colour, roughly


@dataclass(frozen=True)
class RecordingEvents:
    covered: dict[str, tuple[float, float]] = field(default_factory=dict)  # board -> covered from, until (s)
    bump: tuple[float, np.ndarray] | None = None  # (time s, camera_T_bumped 4x4): the camera moves then

    def covered_at(self, t: float) -> list[str]:
        return [name for name, (start, end) in self.covered.items() if start <= t < end]


@dataclass(frozen=True)
class SimRecordingFrame:
    index: int
    stamp: float  # s, simulated time since the recording began
    image: np.ndarray  # BGR uint8
    readings: dict[str, float]  # rad, what the encoders reported at the capture
    true_angles: np.ndarray  # (n,) rad, link side
    true_base_T_camera: np.ndarray  # 4x4, m
    covered: tuple[str, ...]  # boards hidden in this image


def record(world: SimWorld, trajectory: Trajectory, rate_hz: float = 30.0,
           events: RecordingEvents = RecordingEvents()) -> Iterator[SimRecordingFrame]:
    """The frames of `world` following `trajectory` from its first pose (the arm is brought there and
    settled first), one every 1/rate_hz s of simulated time until the trajectory ends."""
    names = world.robot.model.joint_names
    offsets = world.faults.offsets_rad
    start = trajectory.angles[0]
    world.command(dict(zip(names, (start - offsets).tolist())))
    world.settle()
    camera_before = world.base_T_camera
    began, frames = world.time, int(trajectory.stamps[-1] * rate_hz) + 1
    for index in range(frames):
        stamp = index / rate_hz
        while world.time - began < stamp - 0.5 / COMMAND_RATE_HZ:
            intended = np.array([np.interp(world.time - began, trajectory.stamps, column)
                                 for column in trajectory.angles.T])
            world.command(dict(zip(names, (intended - offsets).tolist())))
            world.step(1.0 / COMMAND_RATE_HZ)
        if events.bump is not None and stamp >= events.bump[0]:
            world.set_camera(camera_before @ events.bump[1])
        covered = tuple(events.covered_at(stamp))
        image = world.render()
        if covered:
            _cover(world, image, covered)
        yield SimRecordingFrame(index, stamp, image, world.encoder_readings(), world.link_angles(),
                                world.base_T_camera, covered)


def _cover(world: SimWorld, image: np.ndarray, boards: tuple[str, ...]) -> None:
    """Paint a flat patch over each named board where the camera sees it, in place."""
    camera_T_base = invert(world.base_T_camera)
    links = world.base_T_links()
    for name in boards:
        board = world.robot.spec.board(name)
        camera_T_board = camera_T_base @ links[board.link] @ board.link_T_board
        corners = board.outline_corners() * (1 + COVER_MARGIN)
        camera_p = transform_points(camera_T_board, corners)
        if np.any(camera_p[:, 2] <= 0):
            continue
        pixels = project(world.camera.camera_matrix, camera_p)
        cv2.fillConvexPoly(image, np.round(pixels).astype(np.int32), COVER_BGR, lineType=cv2.LINE_AA)

"""Simulated frames for the benchmark: a few worlds, each with its own faults, seen in many poses.

A world keeps its faults (calibration offsets, backlash) across its poses, as a real arm
does between calibrations; each pose is a new arm configuration and camera placement drawn
like fidex_graph.synthetic.scenes's scenes, commanded through the miscalibrated servos and settled.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from fidex_graph.vision.board_observation import BoardObservation, group_by_board
from fidex_graph.vision.detection import detect_markers, make_detector
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import sample_scene
from fidex.service.sim.world import SimWorld


@dataclass
class SimFrame:
    world: SimWorld  # alive while the frame is scored (renders estimate masks)
    index: int
    angles: np.ndarray  # true link-side angles (rad)
    base_T_camera: np.ndarray  # true camera pose (m)
    encoders: dict[str, float]  # raw readings (rad), true = reading + offset
    true_offsets: np.ndarray  # (n,) rad
    true_mask: np.ndarray  # (H, W) bool, the robot's pixels
    observations: list[BoardObservation]
    distance_m: float  # camera to the arm's middle

    @property
    def boards_seen(self) -> int:
        return len(self.observations)


# Poses tried per frame before taking one whose base board shows fewer markers than asked.
MAX_POSE_TRIES = 20


def simulated_frames(robot: Robot, rng: np.random.Generator, worlds: int, poses_per_world: int, *,
                     upside_down: bool = False, base_markers: int = 0) -> Iterator[SimFrame]:
    """Frames from `worlds` worlds of `poses_per_world` poses each.

    `base_markers` > 0 keeps only views whose base board shows at least that many detected
    markers — how a user sets the camera up — trying up to MAX_POSE_TRIES poses per frame.
    The choice rests on the shared detections alone, so it favours no method.
    """
    detector = make_detector(robot.spec)
    index = 0
    for _ in range(worlds):
        first = sample_scene(robot, rng, upside_down=upside_down)
        with SimWorld(robot, rng, first.camera, first.base_T_camera, upside_down=upside_down,
                      initial_angles=first.angles) as world:
            for pose in range(poses_per_world):
                for attempt in range(MAX_POSE_TRIES):
                    scene = first if pose == attempt == 0 else sample_scene(robot, rng, upside_down=upside_down)
                    frame = _frame(robot, world, scene, detector, index)
                    if _base_markers(robot, frame) >= base_markers:
                        break
                yield frame
                index += 1


def _base_markers(robot: Robot, frame: SimFrame) -> int:
    return sum(len(o.marker_ids) for o in frame.observations if o.board.link == robot.model.root)


def _frame(robot: Robot, world: SimWorld, scene, detector, index: int) -> SimFrame:
    offsets = world.faults.offsets_rad
    # A perfectly calibrated user would send angle - offset: the arm lands within play and compliance.
    world.command(dict(zip(robot.model.joint_names, (scene.angles - offsets).tolist())))
    world.settle()
    world.set_camera(scene.base_T_camera)
    image = world.render()
    observations = group_by_board(robot.spec, detect_markers(detector, image), scene.camera)
    look_at = np.linalg.norm(scene.base_T_camera[:3, 3] - robot.facts.base_p_workspace)
    return SimFrame(world, index, world.link_angles(), scene.base_T_camera.copy(), world.encoder_readings(),
                    offsets.copy(), world.render_segmentation() >= 0, observations, float(look_at))

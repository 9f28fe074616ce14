"""The demo's targets: poses near the start that the fixed camera still sees as well as the start."""

from __future__ import annotations

import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import Scene, facing_boards, is_above_mount, working_range

REACH_RAD = 0.3  # each joint of a target lies within this of the start
ATTEMPTS = 2000


def pick_targets(robot: Robot, start: np.ndarray, base_T_camera: np.ndarray, camera: CameraIntrinsics,
                 count: int, rng: np.random.Generator) -> list[np.ndarray]:
    """`count` link-angle targets (rad, model order) within REACH_RAD of `start` per joint, inside
    the working range, above the mount, and facing the camera with every board the start does,
    so each move is as observable as the start. ValueError if the draws cannot find them."""
    lower, upper = working_range(robot)
    needed = set(facing_boards(robot, Scene(start, base_T_camera, camera)))
    targets = []
    for _ in range(ATTEMPTS):
        target = np.clip(start + rng.uniform(-REACH_RAD, REACH_RAD, start.shape), lower, upper)
        if is_above_mount(robot, target) and needed <= set(facing_boards(robot, Scene(target, base_T_camera, camera))):
            targets.append(target)
            if len(targets) == count:
                return targets
    raise ValueError(f"only {len(targets)} of {count} targets near the start keep boards {sorted(needed)} in view "
                     f"after {ATTEMPTS} draws: try another --seed")

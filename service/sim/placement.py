"""Where the simulated world puts objects: standing on the table, in the camera's view, clear of the arm
and of each other, and where the arm can grasp them from above.

Poses are `base_T_object` (4x4, m) in the robot's base frame. An object stands on its -z face (both
shipped objects carry no board there), turned about the vertical at random. Candidates are drawn
uniformly over a half disc in front of the shoulder_pan axis and kept when every check passes, the
cheap ones first; the grasp check is the one fidex's own grasp would make (fidex_graph.model.grasping).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from fidex_graph.model.grasping import solve_grasp
from fidex_graph.model.objects import ObjectSpec, standing_pose
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert, transform_points
from fidex_graph.vision.camera import CameraIntrinsics

PLACEMENT_TRIES = 400  # candidates per object before giving up
# The half disc candidates come from, around the shoulder_pan axis: the SO-100 grasps from above out to
# ~0.3 m there (measured with solve_grasp on the puck); nearer than 0.08 m its own base is in the way.
PLACEMENT_RADII_M = (0.08, 0.32)
VIEW_MARGIN_PX = 20  # every corner of the object's bounding box this far inside the image
GRASP_CHECK_RESTARTS = 4  # a reachable placement converges from the closest starts; more only slow a miss


class PlacementError(ValueError):
    """No placement passes every check."""


def in_view(spec: ObjectSpec, base_T_object: np.ndarray, camera: CameraIntrinsics, base_T_camera: np.ndarray) -> bool:
    """Whether all eight corners of the object's bounding box lie in front of the camera and at least
    VIEW_MARGIN_PX inside its image."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    camera_p = transform_points(invert(base_T_camera) @ base_T_object, signs * spec.shape.extents / 2)
    if np.any(camera_p[:, 2] <= 0):
        return False
    pixels = camera_p @ camera.camera_matrix.T
    pixels = pixels[:, :2] / pixels[:, 2:]
    inside = ((pixels >= VIEW_MARGIN_PX) & (pixels <= np.array([camera.width, camera.height]) - 1 - VIEW_MARGIN_PX))
    return bool(np.all(inside))


def graspable(robot: Robot, spec: ObjectSpec, base_T_object: np.ndarray, arm_angles: np.ndarray,
              rng: np.random.Generator) -> bool:
    """Whether solve_grasp reaches the object's grasp frame within the joint limits."""
    base_T_grasp = base_T_object @ spec.grasp.object_T_grasp
    return solve_grasp(robot, base_T_grasp, spec.grasp.width, arm_angles, rng=rng,
                       restarts=GRASP_CHECK_RESTARTS).converged


def sample_placements(robot: Robot, objects: Sequence[ObjectSpec], rng: np.random.Generator, *,
                      camera: CameraIntrinsics, base_T_camera: np.ndarray, arm_angles: np.ndarray, table_z: float,
                      is_clear: Callable[[ObjectSpec, np.ndarray, dict[str, np.ndarray]], bool]) -> dict[str, np.ndarray]:
    """base_T_object for each object in turn: standing on the plane base z = table_z (m), in view, clear (`is_clear(spec,
    base_T_object, placed)` says whether it keeps off the arm and the objects `placed` so far) and graspable
    from the arm at `arm_angles` (rad). PlacementError when PLACEMENT_TRIES candidates all fail."""
    base_p_axis = robot.model.joints[0].parent_T_child_zero[:3, 3]
    front = robot.facts.base_front
    side = np.cross((0.0, 0.0, 1.0), front)
    placed: dict[str, np.ndarray] = {}
    for spec in objects:
        for _ in range(PLACEMENT_TRIES):
            # uniform over the half disc's area: the radius's square is uniform
            radius = np.sqrt(rng.uniform(PLACEMENT_RADII_M[0] ** 2, PLACEMENT_RADII_M[1] ** 2))
            bearing = rng.uniform(-np.pi / 2, np.pi / 2)
            base_p = base_p_axis + radius * (np.cos(bearing) * front + np.sin(bearing) * side)
            pose = standing_pose(spec, base_p[:2], rng.uniform(0.0, 2 * np.pi), table_z)
            if (in_view(spec, pose, camera, base_T_camera) and is_clear(spec, pose, placed)
                    and graspable(robot, spec, pose, arm_angles, rng)):
                placed[spec.name] = pose
                break
        else:
            raise PlacementError(f"no place for object {spec.name!r} in {PLACEMENT_TRIES} tries: in view of the "
                                 f"camera, clear of the arm and the other objects, and graspable")
    return placed

"""Which boards and markers a camera can see, from the robot's state: poses, facing, image bounds.

Shared by the synthetic scenes (ground truth) and guided detection (predictions). Frames and
units as everywhere in fidex_graph: 4x4 `parent_T_child` poses in metres, the OpenCV camera
frame (x right, y down, z forward), pixels with pixel (0, 0) centred at coordinate (0, 0),
so an image spans [-0.5, width - 0.5] x [-0.5, height - 0.5].
"""

from __future__ import annotations

import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.model.exoskeleton import BoardSpec, ExoskeletonSpec
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.model.transforms import invert, transform_points

MAX_FACING_ANGLE_DEG = 80.0  # a board faces the camera when its +z is closer than this to the ray


def camera_T_boards(spec: ExoskeletonSpec, model: RobotModel, base_T_camera: np.ndarray,
                    angles: np.ndarray) -> dict[str, np.ndarray]:
    """Every board's pose (4x4, m) in the camera frame, by board name, at joint angles (rad)."""
    camera_T_base = invert(base_T_camera)
    poses = model.link_poses(angles)
    return {board.name: camera_T_base @ poses[board.link] @ board.link_T_board for board in spec.boards}


def cos_view_angle(camera_T_board: np.ndarray) -> float:
    """Cosine of the angle between the board's +z and the ray from its centre to the camera."""
    to_camera = -camera_T_board[:3, 3]
    return float(camera_T_board[:3, 2] @ to_camera / np.linalg.norm(to_camera))


def faces_camera(camera_T_board: np.ndarray, max_angle_deg: float = MAX_FACING_ANGLE_DEG) -> bool:
    """Whether the printed face is turned to the camera by less than `max_angle_deg`."""
    return cos_view_angle(camera_T_board) > np.cos(np.radians(max_angle_deg))


def inside_image(pixels: np.ndarray, camera: CameraIntrinsics, margin_px: float = 0.0) -> np.ndarray:
    """Whether pixels (..., 2) lie at least `margin_px` inside the image's extent (bool, shape ...)."""
    u, v = pixels[..., 0], pixels[..., 1]
    low = margin_px - 0.5
    return (u >= low) & (u <= camera.width - 0.5 - margin_px) & (v >= low) & (v <= camera.height - 0.5 - margin_px)


def board_marker_pixels(board: BoardSpec, camera_T_board: np.ndarray, camera: CameraIntrinsics,
                        margin_px: float = 0.0) -> dict[int, np.ndarray]:
    """Marker id -> (4, 2) pixels (OpenCV corner order, through the camera's distortion) of the
    board's markers that are in front of the camera and at least `margin_px` inside the image.

    Ignores whether the board faces the camera.
    """
    camera_p = transform_points(camera_T_board, board.marker_corners().reshape(-1, 3)).reshape(-1, 4, 3)
    in_front = np.all(camera_p[:, :, 2] > 0.0, axis=1)
    if not in_front.any():
        return {}
    pixels = np.full(camera_p.shape[:2] + (2,), np.nan)
    pixels[in_front] = camera.project(camera_p[in_front].reshape(-1, 3)).reshape(-1, 4, 2)
    shown = in_front & np.all(inside_image(pixels, camera, margin_px), axis=1)
    return {board.ids[k]: pixels[k] for k in np.flatnonzero(shown)}

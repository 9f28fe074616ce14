"""A fidex pinhole camera as a MuJoCo camera.

MuJoCo renders an ideal pinhole with square pixels, its principal point at the image centre
and a vertical field of view `fovy`. Its image plane spans [0, W] x [0, H] with pixel centres
at half-integers, which in OpenCV's convention (pixel (0, 0) centred at (0, 0)) puts the
centre at ((W - 1) / 2, (H - 1) / 2): exactly `CameraIntrinsics.pinhole`.

Frames: an OpenCV camera looks along +z with x right and y down; a MuJoCo camera looks along
-z with x right and y up, so `opencv_R_mujoco = diag(1, -1, -1)`.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render on the CPU through EGL (Mesa)

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fidex_graph.vision.camera import CameraIntrinsics  # noqa: E402

PIXEL_TOLERANCE = 1e-6  # how far (px) the principal point may sit off the centre, and fx off fy
OPENCV_R_MUJOCO = np.diag([1.0, -1.0, -1.0])


class SimCameraError(ValueError):
    """Intrinsics MuJoCo cannot render."""


def fovy_deg(camera: CameraIntrinsics) -> float:
    """MuJoCo's vertical field of view (deg) for `camera`, which must be an undistorted pinhole with
    square pixels and its principal point at ((W - 1) / 2, (H - 1) / 2)."""
    k = camera.camera_matrix
    centre = ((camera.width - 1) / 2, (camera.height - 1) / 2)
    if camera.has_distortion:
        raise SimCameraError("MuJoCo renders an ideal pinhole: the camera must have no distortion")
    if abs(k[0, 0] - k[1, 1]) > PIXEL_TOLERANCE or abs(k[0, 1]) > PIXEL_TOLERANCE:
        raise SimCameraError(f"MuJoCo renders square pixels: fx {k[0, 0]} != fy {k[1, 1]} (or skew {k[0, 1]})")
    if abs(k[0, 2] - centre[0]) > PIXEL_TOLERANCE or abs(k[1, 2] - centre[1]) > PIXEL_TOLERANCE:
        raise SimCameraError(f"MuJoCo renders the principal point at the image centre {centre} px; "
                             f"this camera has ({k[0, 2]}, {k[1, 2]}) px")
    return float(np.degrees(2.0 * np.arctan(camera.height / (2.0 * k[1, 1]))))


def mujoco_camera_pose(world_T_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo camera position (3,, m) and quaternion (4,, w x y z) for an OpenCV camera pose (4x4, m)."""
    world_R_mujoco = world_T_camera[:3, :3] @ OPENCV_R_MUJOCO
    quaternion = np.zeros(4)
    mujoco.mju_mat2Quat(quaternion, np.ascontiguousarray(world_R_mujoco).ravel())
    return world_T_camera[:3, 3].copy(), quaternion

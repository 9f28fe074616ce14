"""Pinhole projection of camera-frame points with its derivatives (OpenCV camera frame).

Points are in the camera frame (x right, y down, z forward, m); pixels follow OpenCV's
convention (pixel (0, 0) has its centre at coordinate (0, 0)).
"""

from __future__ import annotations

import numpy as np


def project(camera_matrix: np.ndarray, camera_p: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) of camera-frame points (N, 3) through a distortion-free K."""
    z = camera_p[:, 2:3]
    return (camera_p[:, :2] / z) * camera_matrix[[0, 1], [0, 1]] + camera_matrix[:2, 2]


def project_with_jacobian(camera_matrix: np.ndarray, camera_p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) and d pixel / d camera_p (N, 2, 3)."""
    fx, fy = camera_matrix[0, 0], camera_matrix[1, 1]
    x, y, z = camera_p[:, 0], camera_p[:, 1], camera_p[:, 2]
    inv_z = 1.0 / z
    pixels = np.stack([fx * x * inv_z + camera_matrix[0, 2], fy * y * inv_z + camera_matrix[1, 2]], axis=1)
    jacobian = np.zeros((len(camera_p), 2, 3))
    jacobian[:, 0, 0] = fx * inv_z
    jacobian[:, 0, 2] = -fx * x * inv_z**2
    jacobian[:, 1, 1] = fy * inv_z
    jacobian[:, 1, 2] = -fy * y * inv_z**2
    return pixels, jacobian


def normalized(camera_p: np.ndarray) -> np.ndarray:
    """(x/z, y/z) for points (N, 3): d pixel / d focal when fx == fy == focal."""
    return camera_p[:, :2] / camera_p[:, 2:3]

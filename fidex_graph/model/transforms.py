"""Rigid transforms as 4x4 homogeneous numpy matrices (metres, radians).

Names follow `parent_T_child`: `a_T_c = a_T_b @ b_T_c`.
"""

from __future__ import annotations

import numpy as np


def rpy_to_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF roll-pitch-yaw (rad, fixed axes x then y then z) to a 3x3 rotation Rz @ Ry @ Rx."""
    roll, pitch, yaw = rpy
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def matrix_to_rpy(rotation: np.ndarray) -> np.ndarray:
    """URDF roll, pitch, yaw (rad) of a rotation matrix: the inverse of rpy_to_matrix, with pitch in
    [-pi/2, pi/2] (at +-pi/2 the roll is taken as zero)."""
    pitch = np.arcsin(np.clip(-rotation[2, 0], -1.0, 1.0))
    if abs(rotation[2, 0]) > 1 - 1e-12:
        return np.array([0.0, pitch, np.arctan2(-rotation[0, 1], rotation[1, 1])])
    return np.array([np.arctan2(rotation[2, 1], rotation[2, 2]), pitch, np.arctan2(rotation[1, 0], rotation[0, 0])])


def axis_angle_to_matrix(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rotation by `angle` (rad) about the unit vector `axis` (Rodrigues), written out for speed."""
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    t = 1.0 - c
    return np.array([[c + t * x * x, t * x * y - s * z, t * x * z + s * y],
                     [t * x * y + s * z, c + t * y * y, t * y * z - s * x],
                     [t * x * z - s * y, t * y * z + s * x, c + t * z * z]])


def skew(v: np.ndarray) -> np.ndarray:
    """The 3x3 matrix [v]x with [v]x @ w == cross(v, w)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def skew_many(v: np.ndarray) -> np.ndarray:
    """[v]x for each row of v (N, 3): shape (N, 3, 3)."""
    out = np.zeros((len(v), 3, 3))
    out[:, 0, 1], out[:, 0, 2], out[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    out[:, 1, 0], out[:, 2, 0], out[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    return out


def make_transform(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 transform from a 3x3 rotation and a translation (m)."""
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = translation
    return t


def transform_from_xyz_rpy(xyz, rpy) -> np.ndarray:
    """4x4 transform from URDF-style xyz (m) and roll-pitch-yaw (rad)."""
    return make_transform(rpy_to_matrix(np.asarray(rpy, float)), np.asarray(xyz, float))


def invert(a_T_b: np.ndarray) -> np.ndarray:
    """b_T_a from a_T_b, without a general matrix inverse."""
    rotation = a_T_b[:3, :3]
    out = np.eye(4)
    out[:3, :3] = rotation.T
    out[:3, 3] = -rotation.T @ a_T_b[:3, 3]
    return out


def transform_points(a_T_b: np.ndarray, b_p: np.ndarray) -> np.ndarray:
    """Points (N, 3) in frame b expressed in frame a."""
    return b_p @ a_T_b[:3, :3].T + a_T_b[:3, 3]


def rotation_angle(rotation: np.ndarray) -> float:
    """Angle (rad) of a 3x3 rotation, robust near 0 and pi."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    sin = np.linalg.norm([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0],
                          rotation[1, 0] - rotation[0, 1]]) / 2.0
    return float(np.arctan2(sin, cos))


def best_angle_about_axis(axis: np.ndarray, rotation: np.ndarray) -> float:
    """The angle theta (rad) minimising ||R(axis, theta) - rotation||_F.

    With R(theta) = cos I + sin [a]x + (1 - cos) a a^T, trace(R(theta)^T M) =
    cos (tr M - a^T M a) + sin tr([a]x^T M) + a^T M a, maximised in closed form.
    """
    along = axis @ rotation @ axis
    return float(np.arctan2(np.trace(skew(axis).T @ rotation), np.trace(rotation) - along))


def so3_log_many(rotations: np.ndarray) -> np.ndarray:
    """Rotation vectors (B, 3) of rotations (B, 3, 3): axis times angle, angle in [0, pi]."""
    cos = np.clip((np.trace(rotations, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0)
    angle = np.arccos(cos)
    vee = np.stack([rotations[:, 2, 1] - rotations[:, 1, 2], rotations[:, 0, 2] - rotations[:, 2, 0],
                    rotations[:, 1, 0] - rotations[:, 0, 1]], axis=1) / 2  # sin(angle) * axis
    sin = np.sin(angle)
    scale = np.where(angle < 1e-8, 1.0 + angle**2 / 6, angle / np.where(sin > 1e-12, sin, 1.0))
    out = vee * scale[:, None]
    for i in np.flatnonzero(angle > np.pi - 1e-3):
        # Near a half turn sin(angle) vanishes: take the axis from the symmetric part instead.
        symmetric = (rotations[i] + rotations[i].T) / 2 - cos[i] * np.eye(3)
        axis = symmetric[np.argmax(np.diag(symmetric))]
        axis = axis / np.linalg.norm(axis)
        out[i] = axis * angle[i] * (1.0 if axis @ vee[i] >= 0 else -1.0)
    return out


def so3_right_jacobian_inverse_many(vectors: np.ndarray) -> np.ndarray:
    """J_r^-1 (B, 3, 3) at rotation vectors (B, 3): d log(R Exp(d)) / d d at d = 0."""
    angle = np.linalg.norm(vectors, axis=1)
    k = skew_many(vectors)
    small = angle < 1e-6
    safe = np.where(small, 1.0, angle)
    coefficient = np.where(small, 1.0 / 12, 1 / safe**2 - (1 + np.cos(safe)) / (2 * safe * np.sin(safe)))
    return np.eye(3) + 0.5 * k + coefficient[:, None, None] * (k @ k)

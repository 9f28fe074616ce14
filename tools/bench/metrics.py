"""Scores of one method on one frame, against the simulation's truth (SI inside, mm/deg out)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert, rotation_angle

WRONG_DEG = 5.0  # an observable joint this far off fails the frame
WRONG_CAMERA_M = 0.020  # so does a camera this far off


@dataclass(frozen=True)
class FrameScore:
    answered: bool
    mask_iou: float
    ee_trans_mm: float
    ee_rot_deg: float
    joint_l2_rad: float
    joint_errors_rad: np.ndarray  # (n,) signed
    cam_trans_mm: float
    cam_rot_deg: float
    ms: float


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def end_effector_error(robot: Robot, true_angles, angles) -> tuple[float, float]:
    """(mm, deg): how far the end-effector point and its link's rotation (robot.toml's end_effector)
    at joint angles `angles` (rad) are from those at `true_angles`."""
    link = robot.facts.end_effector_link
    true_ee = robot.model.link_poses(np.asarray(true_angles, float))[link]
    ee = robot.model.link_poses(np.asarray(angles, float))[link]
    ee_offset = robot.base_p_end_effector(angles) - robot.base_p_end_effector(true_angles)
    return float(np.linalg.norm(ee_offset) * 1e3), float(np.degrees(rotation_angle(true_ee[:3, :3].T @ ee[:3, :3])))


def score(robot: Robot, true_angles, true_base_T_camera, true_mask, angles, base_T_camera,
          estimate_mask, ms: float) -> FrameScore:
    model = robot.model
    if angles is None:
        nan = float("nan")
        return FrameScore(False, 0.0, nan, nan, nan, np.full(len(model.joints), np.nan), nan, nan, ms)
    ee_mm, ee_deg = end_effector_error(robot, true_angles, angles)
    camera = invert(true_base_T_camera) @ base_T_camera
    errors = np.asarray(angles) - true_angles
    return FrameScore(True, mask_iou(true_mask, estimate_mask), ee_mm, ee_deg, float(np.linalg.norm(errors)), errors,
                      float(np.linalg.norm(camera[:3, 3]) * 1e3), float(np.degrees(rotation_angle(camera[:3, :3]))),
                      ms)


def failed(frame_score: FrameScore, observable: np.ndarray) -> bool:
    """No answer, an observable joint over WRONG_DEG off, or the camera over WRONG_CAMERA_M off."""
    if not frame_score.answered:
        return True
    return bool(np.any(np.abs(frame_score.joint_errors_rad[observable]) > np.radians(WRONG_DEG))
                or frame_score.cam_trans_mm > WRONG_CAMERA_M * 1e3)

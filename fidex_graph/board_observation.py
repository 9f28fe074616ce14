"""From marker detections to per-board observations and per-board PnP pose hypotheses."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fidex_graph.camera import CameraIntrinsics
from fidex_graph.detection import MarkerDetection
from fidex_graph.exoskeleton import BoardSpec, ExoskeletonSpec
from fidex_graph.projection import project_with_jacobian
from fidex_graph.transforms import axis_angle_to_matrix, make_transform, skew_many, transform_points


@dataclass(frozen=True)
class BoardObservation:
    board: BoardSpec
    marker_ids: tuple[int, ...]  # detected ids on this board
    board_p: np.ndarray  # (n, 4, 3) marker corners in the board frame (m)
    pixels: np.ndarray  # (n, 4, 2) detected corners, undistorted to the pinhole model (px)

    def without(self, marker_ids: set[int]) -> "BoardObservation | None":
        keep = [k for k, i in enumerate(self.marker_ids) if i not in marker_ids]
        if not keep:
            return None
        return BoardObservation(self.board, tuple(self.marker_ids[k] for k in keep),
                                self.board_p[keep], self.pixels[keep])


@dataclass(frozen=True)
class PoseHypothesis:
    camera_T_board: np.ndarray  # 4x4 (m)
    rms_px: float  # corner reprojection RMS at this pose
    covariance: np.ndarray  # 6x6 in gtsam Pose3 tangent order (rotation, translation), right-perturbation


def group_by_board(spec: ExoskeletonSpec, detections: list[MarkerDetection],
                   camera: CameraIntrinsics) -> list[BoardObservation]:
    """Detections sorted onto the spec's boards; ids not in the spec and repeated ids are dropped."""
    lookup = spec.marker_lookup()
    counts: dict[int, int] = {}
    for detection in detections:
        counts[detection.marker_id] = counts.get(detection.marker_id, 0) + 1
    per_board: dict[int, list[tuple[int, int, np.ndarray]]] = {}
    for detection in detections:
        # An id seen twice in one image cannot be told apart from its impostor: drop both.
        if detection.marker_id not in lookup or counts[detection.marker_id] > 1:
            continue
        board_index, marker_index = lookup[detection.marker_id]
        per_board.setdefault(board_index, []).append((detection.marker_id, marker_index, detection.corners))
    observations = []
    for board_index in sorted(per_board):
        board = spec.boards[board_index]
        entries = sorted(per_board[board_index], key=lambda e: e[1])
        corners = board.marker_corners()
        pixels = camera.undistort(np.concatenate([e[2] for e in entries])).reshape(-1, 4, 2)
        observations.append(BoardObservation(board, tuple(e[0] for e in entries),
                                             corners[[e[1] for e in entries]], pixels))
    return observations


def board_pose_hypotheses(observation: BoardObservation, camera_matrix: np.ndarray,
                          corner_sigma_px: float) -> list[PoseHypothesis]:
    """Both IPPE solutions for a planar board, lowest reprojection error first.

    On small boards the two mirror-image solutions can be close in error and the lower one
    wrong (FACTS.md), so the caller decides between them with kinematic context.
    """
    object_points = observation.board_p.reshape(-1, 3)
    image_points = observation.pixels.reshape(-1, 2)
    count, rvecs, tvecs, _ = cv2.solvePnPGeneric(object_points, image_points, camera_matrix, None,
                                                 flags=cv2.SOLVEPNP_IPPE)
    hypotheses = []
    for rvec, tvec in zip(rvecs[:count], tvecs[:count]):
        rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, camera_matrix, None, rvec, tvec)
        angle = float(np.linalg.norm(rvec))
        rotation = np.eye(3) if angle == 0 else axis_angle_to_matrix(rvec.ravel() / angle, angle)
        camera_T_board = make_transform(rotation, tvec.ravel())
        residual, jacobian = _reprojection(camera_T_board, object_points, image_points, camera_matrix)
        information = jacobian.T @ jacobian / corner_sigma_px**2
        hypotheses.append(PoseHypothesis(camera_T_board, float(np.sqrt(np.mean(residual**2))),
                                         np.linalg.inv(information)))
    return sorted(hypotheses, key=lambda h: h.rms_px)


def _reprojection(camera_T_board, board_p, pixels, camera_matrix):
    """Residual (2N,) and its Jacobian (2N, 6) w.r.t. camera_T_board · Exp(xi)."""
    camera_p = transform_points(camera_T_board, board_p)
    predicted, d_pixel = project_with_jacobian(camera_matrix, camera_p)
    rotation = camera_T_board[:3, :3]
    d_point = np.concatenate([-rotation @ skew_many(board_p),
                              np.broadcast_to(rotation, (len(board_p), 3, 3))], axis=2)
    return (predicted - pixels).ravel(), (d_pixel @ d_point).reshape(-1, 6)

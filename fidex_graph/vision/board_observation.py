"""From marker detections to per-board observations and per-board PnP pose hypotheses."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.detection import MarkerDetection
from fidex_graph.model.exoskeleton import BoardSpec, ExoskeletonSpec
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.vision.projection import project_with_jacobian
from fidex_graph.model.transforms import make_transform, skew_many, transform_points


@dataclass(frozen=True)
class BoardObservation:
    board: BoardSpec
    marker_ids: tuple[int, ...]  # detected ids on this board
    board_p: np.ndarray  # (n, 4, 3) marker corners in the board frame (m)
    pixels: np.ndarray  # (n, 4, 2) detected corners, undistorted to the pinhole model (px)
    recovered: np.ndarray | None = None  # (n,) bool: found by board recovery, corners unrefined

    def __post_init__(self):
        if self.recovered is None:
            object.__setattr__(self, "recovered", np.zeros(len(self.marker_ids), bool))

    def without(self, marker_ids: set[int]) -> "BoardObservation | None":
        keep = [k for k, i in enumerate(self.marker_ids) if i not in marker_ids]
        if not keep:
            return None
        return BoardObservation(self.board, tuple(self.marker_ids[k] for k in keep),
                                self.board_p[keep], self.pixels[keep], self.recovered[keep])


@dataclass(frozen=True)
class PoseHypothesis:
    camera_T_board: np.ndarray  # 4x4 (m)
    rms_px: float  # corner reprojection RMS at this pose


def group_by_board(spec: ExoskeletonSpec, detections: list[MarkerDetection],
                   camera: CameraIntrinsics) -> list[BoardObservation]:
    """Detections sorted onto the spec's boards; ids not in the spec and repeated ids are dropped."""
    lookup = spec.marker_lookup()
    counts: dict[int, int] = {}
    for detection in detections:
        counts[detection.marker_id] = counts.get(detection.marker_id, 0) + 1
    per_board: dict[int, list[tuple[int, int, np.ndarray, bool]]] = {}
    for detection in detections:
        # An id seen twice in one image cannot be told apart from its impostor: drop both.
        if detection.marker_id not in lookup or counts[detection.marker_id] > 1:
            continue
        board_index, marker_index = lookup[detection.marker_id]
        per_board.setdefault(board_index, []).append((detection.marker_id, marker_index, detection.corners,
                                                      detection.recovered))
    observations = []
    for board_index in sorted(per_board):
        board = spec.boards[board_index]
        entries = sorted(per_board[board_index], key=lambda e: e[1])
        corners = board.marker_corners()
        pixels = camera.undistort(np.concatenate([e[2] for e in entries])).reshape(-1, 4, 2)
        observations.append(BoardObservation(board, tuple(e[0] for e in entries), corners[[e[1] for e in entries]],
                                             pixels, np.array([e[3] for e in entries])))
    return observations


def group_by_object(objects: Sequence[ObjectSpec], detections: list[MarkerDetection], camera: CameraIntrinsics
                    ) -> dict[str, tuple[ObjectSpec, list[BoardObservation]]]:
    """The detections of each object sorted onto its boards: name -> (spec, observations), for the
    objects with at least one marker seen."""
    out = {}
    for spec in objects:
        observations = group_by_board(spec.fiducials, detections, camera)
        if observations:
            out[spec.name] = (spec, observations)
    return out


def board_pose_hypotheses(observation: BoardObservation, camera_matrix: np.ndarray) -> list[PoseHypothesis]:
    """Both IPPE solutions for a planar board, lowest reprojection error first.

    On small boards the two mirror-image solutions can be close in error and the lower one
    wrong (FACTS.md), so the caller decides between them with kinematic context.
    """
    object_points = observation.board_p.reshape(-1, 3)
    image_points = observation.pixels.reshape(-1, 2)
    count, rvecs, tvecs, errors = cv2.solvePnPGeneric(object_points, image_points, camera_matrix, None,
                                                      flags=cv2.SOLVEPNP_IPPE)
    hypotheses = [PoseHypothesis(_transform(rvec, tvec), float(error))
                  for rvec, tvec, error in zip(rvecs[:count], tvecs[:count], np.ravel(errors)[:count])]
    return sorted(hypotheses, key=lambda h: h.rms_px)


def refined_pose(observation: BoardObservation, camera_T_board: np.ndarray, camera_matrix: np.ndarray,
                 corner_sigma_px: float) -> tuple[np.ndarray, np.ndarray]:
    """The least-squares board pose near `camera_T_board` and its 6x6 covariance.

    Covariance in gtsam Pose3 tangent order (rotation, translation), right perturbation, from
    the corner noise `corner_sigma_px`.
    """
    object_points = observation.board_p.reshape(-1, 3)
    image_points = observation.pixels.reshape(-1, 2)
    rvec, _ = cv2.Rodrigues(camera_T_board[:3, :3])
    rvec, tvec = cv2.solvePnPRefineLM(object_points, image_points, camera_matrix, None, rvec,
                                      camera_T_board[:3, 3].reshape(3, 1).copy())
    refined = _transform(rvec, tvec)
    jacobian = _reprojection_jacobian(refined, object_points, camera_matrix)
    return refined, np.linalg.inv(jacobian.T @ jacobian) * corner_sigma_px**2


def _transform(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    return make_transform(cv2.Rodrigues(rvec)[0], np.ravel(tvec))


def _reprojection_jacobian(camera_T_board, board_p, camera_matrix) -> np.ndarray:
    """d pixels (2N) / d xi (6) for camera_T_board * Exp(xi)."""
    camera_p = transform_points(camera_T_board, board_p)
    _, d_pixel = project_with_jacobian(camera_matrix, camera_p)
    rotation = camera_T_board[:3, :3]
    d_point = np.concatenate([-rotation @ skew_many(board_p), np.broadcast_to(rotation, (len(board_p), 3, 3))], axis=2)
    return (d_pixel @ d_point).reshape(-1, 6)

"""Several cameras seeing the robot at the same instant: what each brings, and where each starts.

Each camera keeps its own intrinsics, image size, pose `base_T_camera`, corner shift (and focal
length when uncalibrated); the joints, offsets and play are the instant's, shared by all. The
solve itself is fidex_graph.solve.estimator.estimate_views; this module holds the values that
cross its boundary and the starting point it builds from each camera's lone solve: every joint
from the camera that sees it best (a joint angle is the same whichever camera looks), then each
camera placed against the robot at those angles by PnP on all of its corners at once.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fidex_graph.model.robot_model import RobotModel
from fidex_graph.model.transforms import invert, transform_points
from fidex_graph.vision.board_observation import BoardObservation, PoseHypothesis
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.projection import project


@dataclass(frozen=True)
class CameraView:
    """One camera's image of the instant being estimated."""

    name: str  # the camera's name: the estimate's `cameras` are keyed by it
    observations: list[BoardObservation]  # its image's boards, corners undistorted through `camera`
    camera: CameraIntrinsics | None  # None: uncalibrated, its focal length joins the graph
    image_size: tuple[int, int]  # (width, height) px

    def __post_init__(self):
        if not self.name:
            raise ValueError("a camera view needs a name")


@dataclass
class CameraEstimate:
    """One camera's part of a several-camera estimate."""

    base_T_camera: np.ndarray  # 4x4 (m), OpenCV camera frame
    covariance: np.ndarray  # 6x6, base_T_camera tangent (rotation rad, then translation m), the joints' share included
    camera_matrix: np.ndarray  # K used; its focal length estimated when the intrinsics were unknown
    focal_sigma_px: float | None = None
    corner_shift_px: float | None = None
    boards: list[str] = field(default_factory=list)
    rejected_markers: list[int] = field(default_factory=list)

    @property
    def sigmas(self) -> tuple[np.ndarray, np.ndarray]:
        """(rotation rad (3,), translation m (3,)), 1 sigma, right perturbation in the camera frame."""
        sigmas = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        return sigmas[:3], sigmas[3:]


def best_seen_angles(angles: list[np.ndarray], sigmas: list[np.ndarray]) -> np.ndarray:
    """(n,) rad: each joint's angle from whichever camera's lone solve gave it the smallest sigma.

    `angles` and `sigmas`: one (n,) array per camera (rad). A joint angle is a relative rotation of
    two links, so one camera's value is a valid start for every camera; only the camera poses
    must then be placed again against the mixed angles (placed_camera).
    """
    angles, sigmas = np.asarray(angles, float), np.asarray(sigmas, float)
    return angles[np.argmin(sigmas, axis=0), np.arange(angles.shape[1])]


def base_p_corners(model: RobotModel, angles: np.ndarray, observations: list[BoardObservation]) -> np.ndarray:
    """(N, 3) every observed marker corner in the base frame (m) with the chain at `angles` (rad)."""
    poses = model.link_poses(angles)
    return np.concatenate([transform_points(poses[o.board.link] @ o.board.link_T_board, o.board_p.reshape(-1, 3))
                           for o in observations])


def candidate_poses(model: RobotModel, angles: np.ndarray, observations: list[BoardObservation],
                    hypotheses: tuple[list[PoseHypothesis], ...]) -> list[np.ndarray]:
    """base_T_camera (4x4) from each board's IPPE poses through the chain at `angles` (rad)."""
    poses = model.link_poses(angles)
    return [poses[o.board.link] @ o.board.link_T_board @ invert(h.camera_T_board)
            for o, board_hypotheses in zip(observations, hypotheses) for h in board_hypotheses]


def placed_camera(model: RobotModel, angles: np.ndarray, observations: list[BoardObservation],
                  camera_matrix: np.ndarray, candidates: list[np.ndarray]) -> tuple[np.ndarray | None, float]:
    """The camera pose (4x4, m) that best reprojects all `observations`' corners onto the chain at
    `angles` (rad), and its corner RMS (px): iterative PnP from each of `candidates` (base_T_camera),
    the best fit kept. All boards at once make the points non-planar, so no mirror ambiguity is left
    once the arm spreads its boards; trying every board's IPPE poses covers a view of one board.
    (None, inf) when no candidate ends with every corner in front of the camera."""
    base_p = base_p_corners(model, angles, observations)
    pixels = np.concatenate([o.pixels.reshape(-1, 2) for o in observations])
    best, best_rms = None, np.inf
    for base_T_camera in candidates:
        camera_T_base = invert(base_T_camera)
        rvec = cv2.Rodrigues(camera_T_base[:3, :3])[0]
        tvec = camera_T_base[:3, 3].reshape(3, 1).copy()
        ok, rvec, tvec = cv2.solvePnP(base_p, pixels, camera_matrix, None, rvec, tvec, useExtrinsicGuess=True,
                                      flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            continue
        camera_T_base = np.eye(4)
        camera_T_base[:3, :3], camera_T_base[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        camera_p = transform_points(camera_T_base, base_p)
        if np.any(camera_p[:, 2] <= 0):
            continue
        rms = float(np.sqrt(np.mean(np.sum((project(camera_matrix, camera_p) - pixels) ** 2, axis=1))))
        if rms < best_rms:
            best, best_rms = invert(camera_T_base), rms
    return best, best_rms

"""The Cramér-Rao bound of the corner model: the best covariance any unbiased estimator reaches.

At the true state, the Fisher information of the detected corners (Gaussian noise of
`corner_sigma_px` per coordinate) is J^T J of the whitened corner residual; its inverse
bounds the covariance of the camera pose and joint angles. A joint with an unbounded (or
huge) bound is not observable from that image whatever the method.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.board_observation import BoardObservation
from fidex_graph.factors import corner_residual, corner_setup
from fidex_graph.robot_model import RobotModel


@dataclass(frozen=True)
class CornerBound:
    joint_sigmas: np.ndarray  # (n,) rad
    camera_covariance: np.ndarray  # 6x6, base_T_camera tangent (rotation rad, translation m), right perturbation


def corner_crlb(model: RobotModel, observations: list[BoardObservation], camera_matrix: np.ndarray,
                angles: np.ndarray, base_T_camera: np.ndarray, corner_sigma_px: float,
                recovered_sigma_px: float | None = None, model_shift: bool = True) -> CornerBound:
    """The bound for the markers in `observations` (only which corners were seen matters).

    `recovered_sigma_px` is the noise of markers found by board recovery (default: the same).
    """
    scale = 1.0 if recovered_sigma_px is None else recovered_sigma_px / corner_sigma_px
    setup = corner_setup(model, observations, sigma_px=corner_sigma_px, recovered_sigma_scale=scale, huber_k=np.inf,
                         camera_matrix=camera_matrix, estimate_focal=False, model_shift=model_shift)
    _, jacobian = corner_residual(setup, base_T_camera, model.kinematics(angles), None, 0.0, True)
    jacobian = jacobian.reshape(-1, jacobian.shape[-1])
    covariance = np.linalg.pinv(jacobian.T @ jacobian, hermitian=True, rcond=1e-12)
    variances = np.diag(covariance)[6:6 + len(model.joints)]
    # pinv gives zero variance along null directions: those joints are unobservable, say so.
    null = _null_joints(jacobian, len(model.joints))
    sigmas = np.where(null, np.inf, np.sqrt(np.maximum(variances, 0)))
    return CornerBound(sigmas, covariance[:6, :6])


def _null_joints(jacobian: np.ndarray, joint_count: int, tolerance: float = 1e-9) -> np.ndarray:
    """Joints that take part in a near-null direction of the information matrix."""
    information = jacobian.T @ jacobian
    values, vectors = np.linalg.eigh(information)
    weak = vectors[:, values < tolerance * max(values.max(), 1e-300)]
    return np.any(np.abs(weak[6:6 + joint_count]) > 1e-3, axis=1) if weak.size else np.zeros(joint_count, bool)

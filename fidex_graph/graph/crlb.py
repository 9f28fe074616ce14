"""The Cramér-Rao bound of the corner model: the best covariance any unbiased estimator reaches.

At the true state, the Fisher information of the detected corners (Gaussian noise of
`corner_sigma_px` per coordinate) is J^T J of the whitened corner residual; its inverse
bounds the covariance of the camera pose and joint angles. A joint with an unbounded (or
huge) bound is not observable from that image whatever the method.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.graph.factors import corner_residual, corner_setup
from fidex_graph.model.robot_model import RobotModel


@dataclass(frozen=True)
class CornerBound:
    joint_sigmas: np.ndarray  # (n,) rad
    camera_covariance: np.ndarray  # 6x6, base_T_camera tangent (rotation rad, translation m), right perturbation;
    # infinite when the camera is not observable (no base board: the shoulder_pan gauge)


def corner_crlb(model: RobotModel, observations: list[BoardObservation], camera_matrix: np.ndarray,
                angles: np.ndarray, base_T_camera: np.ndarray, corner_sigma_px: float,
                recovered_sigma_px: float | None = None, model_shift: bool = True,
                joint_prior_sigmas: np.ndarray | None = None) -> CornerBound:
    """The bound for the markers in `observations` (only which corners were seen matters).

    `recovered_sigma_px` is the noise of markers found by board recovery (default: the same).
    `joint_prior_sigmas` (n,) rad adds independent Gaussian priors on the joints (an encoder
    with its offset prior), giving the Bayesian bound of an estimator that uses them.
    """
    scale = 1.0 if recovered_sigma_px is None else recovered_sigma_px / corner_sigma_px
    setup = corner_setup(model, observations, sigma_px=corner_sigma_px, recovered_sigma_scale=scale, huber_k=np.inf,
                         camera_matrix=camera_matrix, estimate_focal=False, model_shift=model_shift)
    _, jacobian = corner_residual(setup, base_T_camera, model.kinematics(angles), None, 0.0, True)
    jacobian = jacobian.reshape(-1, jacobian.shape[-1])
    information = jacobian.T @ jacobian
    if joint_prior_sigmas is not None:
        joints = np.arange(6, 6 + len(model.joints))
        information[joints, joints] += 1 / np.asarray(joint_prior_sigmas) ** 2
    covariance = np.linalg.pinv(information, hermitian=True, rcond=1e-12)
    variances = np.diag(covariance)[6:6 + len(model.joints)]
    # pinv gives zero variance along null directions: those joints are unobservable, say so.
    null = _null_parameters(information)
    sigmas = np.where(null[6:6 + len(model.joints)], np.inf, np.sqrt(np.maximum(variances, 0)))
    camera = np.full((6, 6), np.inf) if null[:6].any() else covariance[:6, :6]
    return CornerBound(sigmas, camera)


def _null_parameters(information: np.ndarray) -> np.ndarray:
    """Parameters that take part in a null direction of the information matrix.

    Null means below both the round-off of the largest eigenvalue and 1e-3 (a sigma of 30 rad):
    any real prior, even the gripper's 0.8 rad offset prior, stays well above it.
    """
    values, vectors = np.linalg.eigh(information)
    weak = vectors[:, values < max(1e-3, 1e-12 * values.max())]
    return np.any(np.abs(weak) > 1e-3, axis=1) if weak.size else np.zeros(len(information), bool)


def efficiency(errors_over_bound) -> float | None:
    """1 / (robust spread of error / bound)^2: 1.0 is an estimator at the bound.

    The spread is 1.4826 x the median absolute value (the standard deviation for Gaussian
    errors), so one wrong-branch frame does not decide it. None without errors.
    """
    z = np.abs(np.asarray(errors_over_bound, float))
    return float(1 / (1.4826 * np.median(z)) ** 2) if z.size else None

"""The Cramér-Rao bound: what a least-squares fit of the same corners reaches, and what it cannot see."""

from dataclasses import replace

import gtsam
import numpy as np
from corner_scenes import frame_where, sees_every_link
from scipy import stats

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.crlb import corner_crlb
from fidex_graph.solve.estimator import estimate_frame

CORNER_SIGMA_PX = 0.3
RUNS = 800
# Family-wise false-alarm rate of the 24 checks below (12 spreads, 12 means), split evenly (Bonferroni).
FALSE_ALARM = 0.01


def test_the_spread_of_errors_over_repeated_noisy_corners_is_the_bound(so100):
    """One scene, its noise-free corners perturbed RUNS times with iid N(0, 0.3 px) per coordinate:
    for every joint and every camera tangent coordinate, the sample std of the estimator's error
    lies in the chi-square interval of the bound's sigma, and the mean error is within the normal
    interval of sigma / sqrt(RUNS). The data have no common corner shift, so the shift is left out
    of both the estimator and the bound; priors and the Huber loss are switched off so the estimator
    is the plain least-squares fit whose covariance the bound is (asymptotically)."""
    frame = frame_where(so100, sees_every_link)  # noise_px=0: the projected corners themselves
    scene, camera = frame.scene, frame.scene.camera
    bound = corner_crlb(so100.model, frame.observations, camera.camera_matrix, scene.angles, scene.base_T_camera,
                        CORNER_SIGMA_PX, model_shift=False)
    bound_sigmas = np.concatenate([bound.joint_sigmas, np.sqrt(np.diag(bound.camera_covariance))])
    assert np.all(np.isfinite(bound_sigmas)) and bound_sigmas.shape == (12,)
    config = EstimatorConfig(marker_corner_sigma_px=CORNER_SIGMA_PX, model_corner_shift=False,
                             weak_joint_prior_sigma_rad=1e6, huber_k=1e6)
    rng = np.random.default_rng(20240611)
    true_camera = gtsam.Pose3(scene.base_T_camera)
    errors = []
    for _ in range(RUNS):
        noisy = [replace(o, pixels=o.pixels + rng.normal(scale=CORNER_SIGMA_PX, size=o.pixels.shape))
                 for o in frame.observations]
        estimate = estimate_frame(so100.model, noisy, camera, (camera.width, camera.height), None, config)
        assert estimate.rejected_markers == []
        joints = np.array([estimate.joints[n] for n in so100.model.joint_names]) - scene.angles
        # The bound's camera tangent: right perturbation, rotation (rad) then translation (m), as gtsam's Pose3.
        camera_error = gtsam.Pose3.Logmap(true_camera.between(gtsam.Pose3(estimate.base_T_camera)))
        errors.append(np.concatenate([joints, camera_error]))
    errors = np.array(errors)
    alpha = FALSE_ALARM / 24
    # (RUNS - 1) s^2 / sigma^2 ~ chi2(RUNS - 1) when sigma is the errors' true sigma.
    low, high = np.sqrt(stats.chi2.ppf([alpha / 2, 1 - alpha / 2], RUNS - 1) / (RUNS - 1))
    ratio = errors.std(axis=0, ddof=1) / bound_sigmas
    assert np.all((low < ratio) & (ratio < high)), (ratio, low, high)
    # The mean over RUNS ~ N(0, sigma^2 / RUNS) for an unbiased estimator at the bound.
    z = errors.mean(axis=0) / (bound_sigmas / np.sqrt(RUNS))
    assert np.all(np.abs(z) < stats.norm.ppf(1 - alpha / 2)), z


def test_unseen_joints_and_the_gauge_are_unbounded(so100):
    frame = frame_where(so100, sees_every_link)
    camera = frame.scene.camera
    seen = [o for o in frame.observations if o.board.name not in ("base", "gripper", "jaw")]
    bound = corner_crlb(so100.model, seen, camera.camera_matrix, frame.scene.angles, frame.scene.base_T_camera, 0.3)
    names = list(so100.model.joint_names)
    assert np.isinf(bound.joint_sigmas[names.index("shoulder_pan")])  # the camera-pan gauge
    assert np.isinf(bound.joint_sigmas[names.index("gripper")])
    assert np.all(np.isinf(bound.camera_covariance))
    assert np.isfinite(bound.joint_sigmas[names.index("elbow_flex")])
    # A prior bounds what the image does not (the Bayesian bound).
    priors = np.full(6, 0.1)
    with_priors = corner_crlb(so100.model, seen, camera.camera_matrix, frame.scene.angles, frame.scene.base_T_camera,
                              0.3, joint_prior_sigmas=priors)
    assert np.all(np.isfinite(with_priors.joint_sigmas)) and np.all(with_priors.joint_sigmas <= 0.1 * (1 + 1e-6))

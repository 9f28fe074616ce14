"""The Cramér-Rao bound: what a least-squares fit of the same corners reaches, and what it cannot see."""

import numpy as np
from corner_scenes import frame_where, sees_every_link

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.crlb import corner_crlb
from fidex_graph.solve.estimator import estimate_frame


def test_bound_matches_the_estimators_own_covariance_on_clean_corners(so100):
    """With iid corner noise the estimator is efficient: its marginal sigmas are the bound."""
    frame = frame_where(so100, sees_every_link)
    camera = frame.scene.camera
    estimate = estimate_frame(so100.model, frame.observations, camera, (camera.width, camera.height), None,
                              EstimatorConfig(marker_corner_sigma_px=0.3, weak_joint_prior_sigma_rad=1e6))
    bound = corner_crlb(so100.model, frame.observations, camera.camera_matrix, frame.scene.angles,
                        frame.scene.base_T_camera, 0.3)
    sigmas = np.array([estimate.joint_sigmas[n] for n in so100.model.joint_names])
    np.testing.assert_allclose(bound.joint_sigmas, sigmas, rtol=1e-3)
    np.testing.assert_allclose(bound.camera_covariance, estimate.camera_covariance, rtol=1e-2, atol=1e-12)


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

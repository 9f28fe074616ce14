"""The temporal factors against central differences and hand-computed cases."""

import gtsam
import numpy as np

from fidex_graph.graph.temporal_factors import (constant_velocity_residual, make_constant_velocity_factor,
                                                make_state_prior_factor, white_acceleration_covariance)

STEP = 1e-7


def test_constant_velocity_factor_jacobians_and_covariance():
    dt, psd, n = 1 / 30, 20.0, 3
    groups = [tuple(gtsam.symbol(letter, frame * 10 + j) for j in range(n)) for frame in (0, 1) for letter in "qv"]
    factor = make_constant_velocity_factor(groups[:2], groups[2:], dt, psd)
    point = np.array([0.2, -0.4, 0.1, 1.0, -0.5, 0.3, 0.24, -0.41, 0.11, 1.1, -0.45, 0.2])
    numeric = np.zeros((2 * n, 4 * n))
    for i in range(4 * n):
        up, down = point.copy(), point.copy()
        up[i] += STEP
        down[i] -= STEP
        numeric[:, i] = (factor.unwhitenedError(_scalars(groups, up)) -
                         factor.unwhitenedError(_scalars(groups, down))) / (2 * STEP)
    jacobian, _ = factor.linearize(_scalars(groups, point)).jacobian()
    np.testing.assert_allclose(jacobian, numeric, atol=1e-4)
    # Per joint, the residual is the one-joint model's: rows 2j, 2j + 1 of joint j's (angle, velocity).
    sqrt_information = np.linalg.cholesky(np.linalg.inv(white_acceleration_covariance(dt, psd))).T
    pairs = point.reshape(4, n)
    expected = constant_velocity_residual(pairs[:2].T, pairs[2:].T, dt, sqrt_information)
    np.testing.assert_allclose(factor.unwhitenedError(_scalars(groups, point)), expected.ravel(), rtol=1e-12)
    # Whitening makes the residual's covariance the identity: its information is the inverse covariance.
    joint_0 = jacobian[:2][:, [2 * n, 3 * n]]
    np.testing.assert_allclose(joint_0.T @ joint_0, np.linalg.inv(white_acceleration_covariance(dt, psd)), rtol=1e-9)


def _scalars(groups, point) -> gtsam.Values:
    values = gtsam.Values()
    for key, value in zip([k for group in groups for k in group], point):
        values.insert(key, float(value))
    return values


def test_state_prior_is_the_mahalanobis_distance_in_local_coordinates():
    rng = np.random.default_rng(8)
    keys = [gtsam.symbol("c", 0), gtsam.symbol("o", 0), gtsam.symbol("o", 1)]
    mean_pose = gtsam.Pose3(gtsam.Pose3.Expmap(rng.normal(size=6)))
    means = gtsam.Values()
    means.insert(keys[0], mean_pose)
    means.insert(keys[1], 0.1)
    means.insert(keys[2], -0.2)
    root = rng.normal(size=(8, 8))
    covariance = root @ root.T / 8 + 0.1 * np.eye(8)
    factor = make_state_prior_factor(keys, means, covariance)
    xi = rng.normal(scale=0.1, size=6)
    values = gtsam.Values()
    values.insert(keys[0], mean_pose.retract(xi))
    values.insert(keys[1], 0.15)
    values.insert(keys[2], -0.3)
    local = np.concatenate([xi, [0.05, -0.1]])
    assert np.isclose(factor.error(values), 0.5 * local @ np.linalg.solve(covariance, local))
    # The pose block's Jacobian against a central difference along the right perturbation.
    jacobian = factor.linearize(values).jacobian()[0][:, :6]
    numeric = np.zeros((8, 6))
    for i in range(6):
        step = np.zeros(6)
        step[i] = 1e-6
        for sign in (1, -1):
            moved = gtsam.Values(values)
            moved.update(keys[0], values.atPose3(keys[0]).retract(sign * step))
            numeric[:, i] += sign * factor.unwhitenedError(moved) / 2e-6
    np.testing.assert_allclose(jacobian, numeric, atol=1e-5)

"""Factors that tie the frames of a recording together: motion, and the prior a condensed window keeps.

The servo readings' factor is the reading model's (fidex_graph.graph.reading_model).
"""

from __future__ import annotations

import gtsam
import numpy as np

from fidex_graph.graph import keys


# Frames closer in time than this (s), a repeated stamp among them, count as this far apart: a
# motion prior over a microsecond is so tight that the window's linear system becomes indeterminate.
MIN_FRAME_INTERVAL_S = 1e-3


def frame_interval(later: float, earlier: float) -> float:
    """The time between two frames' stamps (s) for the motion model."""
    return max(later - earlier, MIN_FRAME_INTERVAL_S)


def white_acceleration_covariance(dt: float, acceleration_psd: float) -> np.ndarray:
    """2x2 covariance of (angle, velocity) after `dt` s of white-noise acceleration with power
    spectral density `acceleration_psd` (rad^2/s^3): q [[dt^3/3, dt^2/2], [dt^2/2, dt]]."""
    return acceleration_psd * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])


def constant_velocity_residual(previous: np.ndarray, current: np.ndarray, dt: float,
                               sqrt_information: np.ndarray) -> np.ndarray:
    """Whitened error (n, 2) of each joint's (angle, velocity) from one frame to the next (`previous`,
    `current`: (n, 2)): the current pair against the previous one carried `dt` s at constant velocity."""
    predicted = np.stack([previous[:, 0] + dt * previous[:, 1], previous[:, 1]], axis=1)
    return (current - predicted) @ sqrt_information.T


def make_constant_velocity_factor(previous_keys: tuple[tuple[int, ...], tuple[int, ...]],
                                  current_keys: tuple[tuple[int, ...], tuple[int, ...]], dt: float,
                                  acceleration_psd: float) -> gtsam.CustomFactor:
    """Every joint's (angle, velocity) at one frame against the next's, for a white-noise acceleration,
    in one factor: `previous_keys` and `current_keys` are (angle keys, velocity keys) of the n joints.
    Its residual is joint-major (angle row, velocity row per joint) and its Jacobians constant."""
    sqrt_information = np.linalg.cholesky(np.linalg.inv(white_acceleration_covariance(dt, acceleration_psd))).T
    d_previous = -sqrt_information @ np.array([[1.0, dt], [0.0, 1.0]])
    groups = [*previous_keys, *current_keys]
    n = len(groups[0])
    # Joint i's key of each group moves rows 2i, 2i + 1 alone, by its column of the 2x2 blocks.
    blocks = np.concatenate([d_previous, sqrt_information], axis=1).T  # (4, 2): one row per group
    columns = np.zeros((4, n, n, 2))
    rows = np.arange(n)
    columns[:, rows, rows, :] = blocks[:, None, :]
    columns = list(columns.reshape(4 * n, 2 * n, 1))
    factor_keys = [key for group in groups for key in group]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        previous, velocity_before, current, velocity = (np.array([values.atDouble(k) for k in group])
                                                        for group in groups)
        if jacobians is not None:
            for i, column in enumerate(columns):
                jacobians[i] = column
        return constant_velocity_residual(np.stack([previous, velocity_before], axis=1),
                                          np.stack([current, velocity], axis=1), dt, sqrt_information).ravel()

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * n), factor_keys, error)


def make_state_prior_factor(prior_keys, means: gtsam.Values, covariance: np.ndarray) -> gtsam.CustomFactor:
    """A joint Gaussian prior on poses and scalars: the local coordinates of each variable at
    `means` (Pose3: Logmap(mean^-1 x), right perturbation; a scalar: x - mean), stacked in key
    order, with `covariance` over them. What a condensed window keeps of its history."""
    prior_keys = list(prior_keys)
    sqrt_information = np.linalg.cholesky(np.linalg.inv(0.5 * (covariance + covariance.T))).T
    bounds = np.cumsum([0] + [keys.dimension(k) for k in prior_keys])

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        local, derivatives = [], []
        for key in prior_keys:
            if keys.is_pose(key):
                xi = gtsam.Pose3.Logmap(means.atPose3(key).between(values.atPose3(key)))
                local.append(xi)
                derivatives.append(gtsam.Pose3.LogmapDerivative(xi))
            else:
                local.append(np.array([values.atDouble(key) - means.atDouble(key)]))
                derivatives.append(np.ones((1, 1)))
        if jacobians is not None:
            for i, derivative in enumerate(derivatives):
                jacobians[i] = sqrt_information[:, bounds[i]:bounds[i + 1]] @ derivative
        return sqrt_information @ np.concatenate(local)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(int(bounds[-1])), prior_keys, error)

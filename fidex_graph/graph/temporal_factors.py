"""Factors that tie the frames of a recording together: servo readings with gear play, and motion.

The gear play. Each joint's encoder reads the motor; the link it carries sits anywhere within
+-b of it (b: half the free travel), and rests against the stop on the side the motor drives
it: a loaded link on its gravity side whatever the motion, an unloaded one on the side of its
acceleration, crossing the play in between (measured in the simulated arm, docs/tracking.md).
With `side` +1 when the motor drives the link towards positive angles,

    link = reading + offset - b * side,   i.e.   reading = angle - offset + b * side.

Which side a frame is on is not known in advance, and a model of it would need the arm's masses
and accelerations, so the factor chooses it: a max-mixture (Olson & Agarwal, "Inference on
networks of mixtures for robust robot mapping", 2012) of the two stops, linearised at the one
the reading fits best, with a Huber loss for frames whose link is crossing the play. Two equal
components cannot settle into a state that explains both stops by one mode; once the offset
sits between the stops, each frame picks its own. A stop's width is the reading's own sigma
widened by what is not yet known of the play and the offset when the factor is made, so that
early frames, taken while the calibration is still vague, carry little weight. With b free
(kept >= 0, or the stops swap names) and one offset shared by many frames, frames on both sides
separate b from the offset; frames all on one side leave only offset - b * side known, and the
priors split it, with sigmas that say so.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.graph.factors import huber_loss_blocks, huber_weighted_blocks, set_diagonal_jacobians


# Frames closer in time than this (s), a repeated stamp among them, count as this far apart: a
# motion prior over a microsecond is so tight that the window's linear system becomes indeterminate.
MIN_FRAME_INTERVAL_S = 1e-3


def frame_interval(later: float, earlier: float) -> float:
    """The time between two frames' stamps (s) for the motion model."""
    return max(later - earlier, MIN_FRAME_INTERVAL_S)

def encoder_play_residual(angles: np.ndarray, offsets: np.ndarray, plays: np.ndarray, readings: np.ndarray,
                          sigma_rad: np.ndarray, scales: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each joint's reading against the stop it fits best: whitened residuals (n,) of the reading
    predicted at that stop minus the reading, their derivatives with respect to (angle, offset,
    play, scale) (n, 4), and the side chosen (n,), +1 or -1. `sigma_rad` (n,) is each stop's width.

    `scales` (n,) rad per reading unit maps readings in a recording's own units (a motor map: angle
    = scale * reading + offset - play * side); None: readings already in rad (scale 1). A NaN
    reading leaves its joint's residual and derivatives zero.
    """
    scales = np.ones_like(angles) if scales is None else scales
    known = np.isfinite(readings)  # a joint without a reading (NaN) adds nothing
    readings = np.where(known, readings, 0.0)
    base = angles - offsets - scales * readings
    side = np.where(base >= 0, -1.0, 1.0)  # the stop at -side * play lies nearer the reading
    residual = np.where(known, (base + plays * side) / sigma_rad, 0.0)
    jacobian = np.stack([np.ones_like(base), -np.ones_like(base), side, -readings], axis=1) / sigma_rad[:, None]
    return residual, jacobian * known[:, None], side


def stop_sigmas(reading_sigma_rad: float, calibration_variance: np.ndarray, play: np.ndarray,
                moving: np.ndarray, unseen: np.ndarray) -> np.ndarray:
    """Each joint's stop width (rad) for a frame's readings: the reading's own sigma and what is not
    yet known of its offset and play (`calibration_variance`, rad^2); for a joint whose reading
    moved since the frame before (`moving`), the play itself, since a link being driven or coming
    to rest may be anywhere within it (a uniform spread, variance b^2 / 3); and for a joint that
    moves no seen board (`unseen`), b: its reading fits either stop as well, two modes 2 b apart
    whose mixture spreads b, so that the frame tells the offset and the play nothing it cannot
    know."""
    spread = np.where(unseen, np.square(play), np.where(moving, np.square(play) / 3.0, 0.0))
    return np.sqrt(reading_sigma_rad**2 + calibration_variance + spread)


def split_sigmas(offset_sigmas: np.ndarray, play_sigmas: np.ndarray, side_counts: np.ndarray, play_prior: float,
                 min_frames: int) -> tuple[np.ndarray, np.ndarray]:
    """Offset and play sigmas (rad) that say when the recording has not told them apart.

    Only frames at rest on both sides of the play separate an offset from its play; with fewer
    than `min_frames` on either side (`side_counts` (2, n): frames seen at rest at the -1 and +1
    stop) only offset - play * side is known, and a solve that still reports the two sharply has
    split them by a guess (its prior, or frames whose side it chose wrongly). There, both sigmas
    are widened by the play's prior.
    """
    split = np.all(side_counts >= min_frames, axis=0)
    widen = np.where(split, 0.0, play_prior**2)
    return np.sqrt(np.square(offset_sigmas) + widen), np.sqrt(np.square(play_sigmas) + widen)


def chosen_sides(angles: np.ndarray, offsets: np.ndarray, readings: np.ndarray) -> np.ndarray:
    """The stop each reading is nearer (+1 / -1, as encoder_play_residual chooses)."""
    return np.where(angles - offsets - readings >= 0, -1.0, 1.0)


def make_encoder_play_factor(joint_keys, offset_keys, play_keys, readings: np.ndarray, sigma_rad: np.ndarray,
                             huber_k: float, scale_keys=None) -> gtsam.CustomFactor:
    """One frame's readings against its angles, the shared offsets and the shared play (and, for
    readings in a recording's own units, the shared scales): one factor, robust per joint."""
    n = len(joint_keys)
    readings = np.asarray(readings, float)
    sigma_rad = np.asarray(sigma_rad, float)
    groups = [joint_keys, offset_keys, play_keys] + ([scale_keys] if scale_keys is not None else [])
    factor_keys = [key for group in groups for key in group]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        angles, offsets, plays, *scales = (np.array([values.atDouble(k) for k in group]) for group in groups)
        residual, jacobian, _ = encoder_play_residual(angles, offsets, plays, readings, sigma_rad,
                                                      scales[0] if scales else None)
        if jacobians is None:
            return huber_loss_blocks(residual[:, None], huber_k).ravel()
        weighted, weighted_jacobian = huber_weighted_blocks(residual[:, None], jacobian[:, None, :], huber_k)
        set_diagonal_jacobians(jacobians, weighted_jacobian[:, 0, :len(groups)])
        return weighted.ravel()

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(n), factor_keys, error)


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

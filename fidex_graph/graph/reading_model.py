"""The reading model every estimator uses: how a servo's reading relates to its joint's angle.

Each joint's link sits within the gears' play of what its encoder reads and, once the motor has
driven it one way, rests against the stop on that side. With `side` +1 after a motion towards
positive angles, -1 after one towards negative angles and `scale` the reading's unit in rad (1
for readings in rad),

    angle = scale * reading + offset - play * side.

The play is signed, |play| half the free travel: positive where the reading leads the link
through the motion (an encoder on the motor side of the gears, as on the simulated arm),
negative where it lags behind it (as on recordings whose encoder sits past the play). Which one
an arm does is estimated, not assumed: a joint seen moving both ways pins offset and play,
sign included.

The side comes from the readings' own history (`PlaySide`), not from the estimate: a solve that
chose each frame's side by its fit (the max-mixture this replaces) could trade the offset against
the play and keep the play at its prior. While the side is unknown (before the first motion, or
while the motor crosses the play after a reversal) the link lies anywhere within the play of the
reading: a Gaussian covering that spread (uniform: variance play^2 / 3), whose frames in a row
share one error and so count for under two (unknown_side_sigmas). A hard interval
(no cost within the play) was tried and dropped: a reading of unknown side then bounds the play
only from below, which a linearised covariance takes for a measurement, and inside the interval
a Gauss-Newton step gets no curvature from the reading at all (an ambiguous first frame ran
15 deg off). Without a calibration a lone image has no play variable and uses
`reading_with_play_sigma_rad`. A link that gravity holds on one side whatever the motion rests
on gravity's side (`gravity_sides`, from the pose): the batch takes its sides from there for the
joints whose readings, against vision's angles, do not jump at the motion's reversals
(`held_by_gravity`); the causal trackers keep the motion's, their Huber loss bounding what such
readings do. Frames on both sides of the play
pin offset and play apart; frames on one side only pin offset - play * side, and the play's
prior splits it, with covariances that say so.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from fidex_graph.graph.factors import huber_loss_blocks, huber_weighted_blocks, set_diagonal_jacobians
from fidex_graph.graph.temporal_factors import make_state_prior_factor

UNKNOWN = 0.0  # the side of a joint whose motion history does not tell it


class PlaySide:
    """The side of the play each joint's link rests on, from its readings fed in time order.

    A reading that moved `crossing` (reading units, per joint) beyond the farthest one of the
    other direction has crossed the play: the side is that direction's. One that turned back
    more than `rest` (the readings' own jitter) from the farthest of its direction, but not yet
    `crossing`, is crossing the play: unknown. Before a joint first moved `crossing`, unknown.
    """

    def __init__(self, rest: np.ndarray | float, crossing: np.ndarray | float):
        self._rest, self._crossing = np.asarray(rest, float), np.asarray(crossing, float)
        self._side: np.ndarray | None = None  # per joint, the side last reached: +1, -1 or 0 (none yet)
        self.unknown_frames: np.ndarray | None = None  # per joint, the frames in a row its side was unknown
        self._low = self._high = None  # per joint, the lowest and highest reading since that side was reached

    def update(self, readings: np.ndarray) -> np.ndarray:
        """The sides (n,) at these readings: +1, -1 or UNKNOWN. A NaN reading keeps its joint's state."""
        readings = np.asarray(readings, float)
        if self._side is None:
            self._side = np.zeros(len(readings))
            self._low, self._high = readings.copy(), readings.copy()
            self.unknown_frames = np.zeros(len(readings))
        known = np.isfinite(readings)
        r = np.where(known, readings, self._low)
        rises = known & (r - self._low > self._crossing) & (self._side <= 0)
        falls = known & (self._high - r > self._crossing) & (self._side >= 0)
        self._side = np.where(rises, 1.0, np.where(falls, -1.0, self._side))
        self._low = np.where(rises | falls, r, np.fmin(self._low, r))
        self._high = np.where(rises | falls, r, np.fmax(self._high, r))
        back = np.where(self._side > 0, self._high - r, np.where(self._side < 0, r - self._low, 0.0))
        sides = np.where(back > self._rest, UNKNOWN, self._side)
        self.unknown_frames = np.where(sides == UNKNOWN, self.unknown_frames + known, 0.0)
        return sides


def play_sides(readings: np.ndarray, rest: np.ndarray | float,
               crossing: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    """The sides of readings (T, n) or (T,) in time order (PlaySide) and the frames in a row each
    had its side unknown, both in the readings' shape."""
    readings = np.asarray(readings, float)
    side = PlaySide(rest, crossing)
    sides, unknown = [], []
    for r in readings.reshape(len(readings), -1):
        sides.append(side.update(r))
        unknown.append(side.unknown_frames)
    return np.array(sides).reshape(readings.shape), np.array(unknown).reshape(readings.shape)


def reading_residual(angles: np.ndarray, offsets: np.ndarray, plays: np.ndarray, readings: np.ndarray,
                     sides: np.ndarray, sigma_rad: np.ndarray,
                     scales: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's whitened residual (n,) of angle against its reading, and its derivatives with
    respect to (angle, offset, play, scale) (n, 4); all (n,) arrays, rad (readings in reading
    units, `scales` rad per unit, None: 1; plays signed, as in the module's docstring).

    A known side: angle - offset - scale * reading + play * side; an unknown one, the reading as
    though at the link, its sigma covering the play (unknown_side_sigmas). A NaN reading adds nothing.
    """
    scales = np.ones_like(angles) if scales is None else scales
    known = np.isfinite(readings)
    readings = np.where(known, readings, 0.0)
    side = np.where(sides != UNKNOWN, sides, 0.0)
    residual = np.where(known, (angles - offsets - scales * readings + plays * side) / sigma_rad, 0.0)
    jacobian = np.stack([np.ones_like(side), -np.ones_like(side), side, -readings], axis=1) / sigma_rad[:, None]
    return residual, jacobian * known[:, None]


def unknown_side_sigmas(sides: np.ndarray, unknown_frames: np.ndarray, stop_sigma_rad: float,
                        play_spread_rad: np.ndarray | float) -> np.ndarray:
    """(n,) each reading's sigma: a stop's on a known side; on an unknown one, that and the spread of
    a link anywhere within the play (uniform: |play| / sqrt(3)), times the frames the side has been
    unknown in a row (`unknown_frames`, this one counted). The frames of one rest share where in
    the play the link sits, so together they count for under pi^2 / 6 frames (the sum of 1 / k^2),
    not k: a still arm does not learn its offset better than the play."""
    spread = np.sqrt(stop_sigma_rad**2 + np.square(play_spread_rad)) * np.maximum(unknown_frames, 1)
    return np.where(sides == UNKNOWN, spread, stop_sigma_rad)


def make_reading_factor(joint_keys, offset_keys, play_keys, readings: np.ndarray, sides: np.ndarray,
                        sigma_rad: np.ndarray, huber_k: float | None = None, scale_keys=None) -> gtsam.CustomFactor:
    """One frame's readings against its angles and the calibration (offsets, play, and for readings
    in a recording's units the scales): one factor, robust per joint with `huber_k`."""
    n = len(joint_keys)
    readings, sides, sigma_rad = (np.asarray(a, float) for a in (readings, sides, sigma_rad))
    groups = [joint_keys, offset_keys, play_keys] + ([scale_keys] if scale_keys is not None else [])
    factor_keys = [key for group in groups for key in group]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        angles, offsets, plays, *scales = (np.array([values.atDouble(k) for k in group]) for group in groups)
        residual, jacobian = reading_residual(angles, offsets, plays, readings, sides, sigma_rad,
                                              scales[0] if scales else None)
        if huber_k is None:
            weighted, weighted_jacobian = residual, jacobian
        elif jacobians is None:
            return huber_loss_blocks(residual[:, None], huber_k).ravel()
        else:
            weighted, blocks = huber_weighted_blocks(residual[:, None], jacobian[:, None, :], huber_k)
            weighted, weighted_jacobian = weighted.ravel(), blocks[:, 0, :]
        if jacobians is not None:  # joint j's reading moves only with joint j's variables
            set_diagonal_jacobians(jacobians, weighted_jacobian[:, :len(groups)])
        return np.asarray(weighted).ravel()

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(n), factor_keys, error)


def lone_reading_factor(joint_key: int, offset_key: int, reading: float, sigma_rad: float) -> gtsam.BetweenFactorDouble:
    """A lone image's reading of one joint, without a calibration: no play variable, the side
    unknown, `sigma_rad` covering the play, so angle - offset - reading (reading_residual with
    play 0). gtsam's own factor: the per-frame solve evaluates it some hundred
    times an image, where a Python factor doubled the solve's time."""
    return gtsam.BetweenFactorDouble(offset_key, joint_key, float(reading), gtsam.noiseModel.Isotropic.Sigma(1, sigma_rad))


@dataclass(frozen=True)
class ReadingModel:
    """The calibration of the reading model, each quantity with its 1-sigma (arrays in joint order, rad)."""

    offsets: np.ndarray
    offset_sigmas: np.ndarray
    play: np.ndarray
    play_sigmas: np.ndarray
    scales: np.ndarray | None = None  # rad per reading unit, when the readings are in the recording's units
    scale_sigmas: np.ndarray | None = None
    covariance: np.ndarray | None = field(default=None, repr=False)  # joint, offsets then play (then scales)
    # (n,) bool: the joints whose play's side is gravity's (held_by_gravity), not the motion's; None: all the motion's
    gravity_sided: np.ndarray | None = None

    def mean_and_covariance(self) -> tuple[np.ndarray, np.ndarray]:
        scaled = self.scales is not None
        mean = np.concatenate([self.offsets, self.play] + ([self.scales] if scaled else []))
        if self.covariance is not None:
            return mean, self.covariance
        return mean, np.diag(np.concatenate([self.offset_sigmas, self.play_sigmas] +
                                            ([self.scale_sigmas] if scaled else [])) ** 2)


def add_calibration(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, calibration_keys,
                    mean: np.ndarray, covariance: np.ndarray) -> None:
    """The calibration's variables (offsets, play, any scales: `calibration_keys`, started at `mean`)
    with their joint prior."""
    means = gtsam.Values()
    for key, value in zip(calibration_keys, mean):
        values.insert(key, float(value))
        means.insert(key, float(value))
    graph.add(make_state_prior_factor(tuple(calibration_keys), means, covariance))


@dataclass(frozen=True)
class FrameReadings:
    """What a caller knows of one frame's readings beyond the readings (a tracker, a fuser): the
    calibration so far, each joint's side (PlaySide) and the sigmas of the reading model."""

    calibration: ReadingModel
    sides: np.ndarray  # (n,) +1, -1 or UNKNOWN
    stop_sigma_rad: float  # a reading at a stop (TrackerConfig.reading_at_stop_sigma_rad)

    def sigmas(self) -> np.ndarray:
        """(n,) each reading's sigma in a lone frame's Gaussian form: a stop's, and for an unknown side
        one covering the play (uniform within +-play, the play itself uncertain)."""
        c = self.calibration
        return unknown_side_sigmas(self.sides, np.ones(len(self.sides)), self.stop_sigma_rad,
                                   np.sqrt((np.square(c.play) + np.square(c.play_sigmas)) / 3.0))


# ------------------------------------------------------------------ gravity's side

GRAVITY_LEVER_M = 0.01  # a joint whose load hangs closer than this to its vertical plane: no side by gravity
GRAVITY_SIDE_FRAMES = 10  # frames a joint's gravity side must show on each side, and part from the motion's
GRAVITY_COVERED = 0.8  # the share of a joint's frames of known motion side gravity's side must know too
GRAVITY_SIGNIFICANCE = 5.0  # sigmas from 0 the play's coefficient on gravity's sides must be...
GRAVITY_DOMINANCE = 3.0  # ...and this many times its coefficient on the motion's


def gravity_sides(model, angles: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0]),
                  margin_m: float = GRAVITY_LEVER_M) -> np.ndarray:
    """(T, n) the stop gravity holds each joint's link against at angles (T, n) rad, as a side
    (+1: pulled towards negative angles, so resting where a positive motion leaves it), UNKNOWN
    where the load's lever is under `margin_m`. The load is taken as the mean position of the
    links and frames (boards, tool) the joint moves, equal weights: the URDFs carry no masses, and
    only the sign of the torque matters away from the balance, which the margin leaves out. `up`
    is the base frame's up (an upright base: +z)."""
    angles = np.atleast_2d(np.asarray(angles, float))
    poses = model.batch_link_poses(angles)
    loads = [link for link in model.links if link != model.root]
    points = np.stack([poses[link][:, :3, 3] for link in loads], axis=1)  # (T, L, 3)
    depends = np.array([model.depends_on(link) for link in loads], float)  # (L, n)
    centres = np.einsum("tlk,lj->tjk", points, depends) / np.maximum(depends.sum(axis=0), 1)[None, :, None]
    axes = np.stack([poses[j.child][:, :3, :3] @ j.axis for j in model.joints], axis=1)  # (T, n, 3)
    origins = np.stack([poses[j.child][:, :3, 3] for j in model.joints], axis=1)
    torque = np.einsum("tjk,tjk->tj", axes, np.cross(centres - origins, -np.asarray(up, float)))  # per unit weight, m
    return np.where(torque < -margin_m, 1.0, np.where(torque > margin_m, -1.0, UNKNOWN))


def unknown_runs(sides: np.ndarray) -> np.ndarray:
    """(T, n) the frames in a row each joint's side has been UNKNOWN (this one counted), 0 where known."""
    runs = np.zeros(sides.shape)
    for t in range(len(sides)):
        runs[t] = np.where(sides[t] == UNKNOWN, (runs[t - 1] if t else 0) + 1, 0)
    return runs


def held_by_gravity(motion: np.ndarray, gravity: np.ndarray, residuals: np.ndarray) -> np.ndarray:
    """(n,) bool: the joints whose play's side to take from gravity rather than from the motion.

    `residuals` (T, n): angle - scale * reading, rad (NaN where not to be used, e.g. angles vision
    does not vouch for), for the frames the sides (T, n) describe. Per joint one least-squares fit
    residual = offset - c * motion_side (- a * gravity_side where gravity showed both sides) over
    the frames where both sides are known. The motion's sides are kept where their coefficient
    is GRAVITY_SIGNIFICANCE sigmas from 0 and GRAVITY_DOMINANCE times gravity's: the readings jump
    at reversals. Otherwise gravity's are taken, for a joint gravity's sides cover in most frames:
    where gravity flips, they pin offset and play; where it holds the link on one side throughout,
    no reading can tell offset from play and gravity's constant side says so (offset - play * side
    known, the play its prior), where the motion's sides would claim a play of 0 known. A joint
    whose gravity side is unknown (a vertical axis, a load over its joint) keeps the motion's."""
    held = np.zeros(motion.shape[1], bool)
    for j in range(motion.shape[1]):
        rows = np.isfinite(residuals[:, j]) & (motion[:, j] != UNKNOWN) & (gravity[:, j] != UNKNOWN)
        if rows.sum() < GRAVITY_COVERED * np.sum(np.isfinite(residuals[:, j]) & (motion[:, j] != UNKNOWN)) or \
                rows.sum() < 2 * GRAVITY_SIDE_FRAMES:
            continue
        g, m, y = gravity[rows, j], motion[rows, j], residuals[rows, j]
        flips = min(np.sum(g > 0), np.sum(g < 0), np.sum(g != m)) >= GRAVITY_SIDE_FRAMES
        design = np.stack([np.ones(len(y)), -m] + ([-g] if flips else []), axis=1)
        coefficients, *_ = np.linalg.lstsq(design, y, rcond=None)
        spread = np.sum(np.square(y - design @ coefficients)) / max(len(y) - design.shape[1], 1)
        sigma = np.sqrt(spread * np.diag(np.linalg.pinv(design.T @ design)))
        c, a = abs(coefficients[1]), abs(coefficients[2]) if flips else 0.0
        held[j] = not (c > GRAVITY_SIGNIFICANCE * sigma[1] and c > GRAVITY_DOMINANCE * a)
    return held

"""The encoder calibration a stream of lone frames keeps (`fidex serve --smooth off`).

Each frame is solved alone (fidex_graph.solve.estimator) with the calibration so far as its prior
and the side of each joint's play from the readings' history (fidex_graph.graph.reading_model);
what the frame added to each joint's offset and play, its posterior with that prior divided out,
is one row of a running weighted least squares per joint: 2x2 information and a 2-vector, O(1)
memory. A frame on a known side measures offset - play * side; one on an unknown side measures
the offset within the play, an error every frame at that rest shares, so all of them together
count for one frame's worth (the play's prior spread, uniform within +-play) and no more.
"""

from __future__ import annotations

import logging

import numpy as np

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.graph.reading_model import UNKNOWN, FrameReadings, PlaySide, ReadingModel
from fidex_graph.solve.estimator import FAILED, FrameEstimate

log = logging.getLogger(__name__)


class RunningCalibration:
    """Offsets and play per joint (rad, true = reading + offset - play * side) from lone frames.

    Call `frame_readings` with each frame's readings in time order, solve the frame with what it
    returns, then `update` with the estimate. A joint is fused where the frame added at least
    MIN_INFORMATION_GAIN of the prior's information: what a frame adds to a joint it does not see
    comes from the weak joint prior and the limits, which every frame repeats. Frames of one pose
    share their errors (the boards' mounting), so no sigma goes below `sigma_floor_rad`. A joint
    whose measurement in a frame disagrees with the calibration beyond GATE_SIGMAS is not fused
    from it (a wrong minimum, or a reading whose side the history has not caught up with);
    RESET_AFTER such frames in a row for one joint mean the calibration itself changed
    (re-homing), and it restarts from the configured prior.
    """

    MIN_INFORMATION_GAIN = 0.2
    GATE_SIGMAS = 5.0
    RESET_AFTER = 5

    def __init__(self, joint_names: tuple[str, ...], config: EstimatorConfig, tracking: TrackerConfig,
                 sigma_floor_rad: float):
        self.joint_names = joint_names
        self._config, self._tracking, self._floor = config, tracking, sigma_floor_rad
        self._play_side = PlaySide(tracking.moving_reading_rad, tracking.play_crossed_rad)
        # All frames at one unknown side together know the offset to the spread of the link within the play.
        self._within_play_information = 3.0 / (tracking.play_prior_rad**2 + tracking.play_prior_sigma_rad**2)
        self._given: FrameReadings | None = None
        self._restart()

    def _restart(self) -> None:
        n, config, tracking = len(self.joint_names), self._config, self._tracking
        prior_mean = np.stack([config.offset_prior_mean_rad, np.full(n, tracking.play_prior_rad)], axis=1)
        prior_information = np.zeros((n, 2, 2))
        prior_information[:, 0, 0] = 1.0 / np.square(config.offset_prior_sigma_rad)
        prior_information[:, 1, 1] = 1.0 / tracking.play_prior_sigma_rad**2
        self._information = prior_information  # (n, 2, 2): the prior's and the known-side frames'
        self._vector = np.einsum("nij,nj->ni", prior_information, prior_mean)  # (n, 2)
        self._within_information = np.zeros(n)  # unknown-side frames: offset information...
        self._within_vector = np.zeros(n)  # ...and information-weighted offsets
        self.observed = np.zeros(n, bool)  # some fused frame informed the joint
        self.frames = 0
        self._rejections = np.zeros(n, int)  # per joint, frames in a row that disagreed
        self._republication = Republication()

    def model(self) -> ReadingModel:
        """The calibration so far, each joint's offset and play with their covariance (floored)."""
        information, vector = self._information.copy(), self._vector.copy()
        within = np.minimum(self._within_information, self._within_play_information)
        information[:, 0, 0] += within
        vector[:, 0] += within * self._within_vector / np.maximum(self._within_information, 1e-300)
        blocks = np.linalg.inv(information) + self._floor**2 * np.eye(2)
        mean = np.linalg.solve(information, vector[..., None])[..., 0]
        n = len(self.joint_names)
        covariance = np.zeros((2 * n, 2 * n))
        rows = np.arange(n)
        for a in range(2):
            for b in range(2):
                covariance[a * n + rows, b * n + rows] = blocks[:, a, b]
        return ReadingModel(mean[:, 0], np.sqrt(blocks[:, 0, 0]), mean[:, 1],
                            np.sqrt(blocks[:, 1, 1]), covariance=covariance)

    def frame_readings(self, readings: dict[str, float]) -> FrameReadings:
        """What the next frame's solve should know: the calibration so far and the sides at `readings`
        (rad by joint name), which must come in time order."""
        sides = self._play_side.update(np.array([readings[name] for name in self.joint_names], float))
        self._given = FrameReadings(self.model(), sides, self._tracking.reading_at_stop_sigma_rad)
        return self._given

    def update(self, estimate: FrameEstimate) -> bool:
        """Fuse one frame's calibration (solved with the last frame_readings); whether the fused
        calibration changed enough to be republished."""
        given = self._given
        if given is None or estimate.status == FAILED or estimate.calibration_covariance is None:
            return False
        n, names = len(self.joint_names), self.joint_names
        prior_mean = np.stack([given.calibration.offsets, given.calibration.play], axis=1)
        prior_covariance = _blocks(given.calibration.covariance, n)
        post_mean = np.stack([[estimate.offsets[k] for k in names], [estimate.play[k] for k in names]], axis=1)
        post_covariance = _blocks(estimate.calibration_covariance, n)
        # The frame saw offset - play * side (the offset alone where the side is unknown): one row each.
        row = np.stack([np.ones(n), np.where(given.sides == UNKNOWN, 0.0, -given.sides)], axis=1)
        prior_variance = np.einsum("ni,nij,nj->n", row, prior_covariance, row)
        post_variance = np.maximum(np.einsum("ni,nij,nj->n", row, post_covariance, row), 1e-300)
        information = 1.0 / post_variance - 1.0 / prior_variance
        informed = information > self.MIN_INFORMATION_GAIN / prior_variance
        predicted = np.sum(row * prior_mean, axis=1)
        # A frame moves the calibration by at most its innovation in prior sigmas; one whose images and
        # readings disagree may also come back looser than its prior (its covariance scaled by the misfit).
        moved = np.abs(np.sum(row * post_mean, axis=1) - predicted) / np.sqrt(prior_variance)
        information = np.where(informed, information, 1.0)
        measured = (np.sum(row * post_mean, axis=1) / post_variance - predicted / prior_variance) / information
        innovation = (measured - predicted) / np.sqrt(prior_variance + 1.0 / information)
        # Per joint: one disagreeing frame is a reading on the wrong side (a reversal the readings have
        # not shown yet) and is left out; RESET_AFTER in a row mean the calibration itself changed.
        disagrees = (informed & (np.abs(innovation) > self.GATE_SIGMAS)) | (moved > self.GATE_SIGMAS)
        self._rejections = np.where(disagrees, self._rejections + 1, np.where(informed, 0, self._rejections))
        if np.any(self._rejections >= self.RESET_AFTER):
            log.warning("%d frames in a row disagree with the encoder calibration of %s: restarting its estimate",
                        self.RESET_AFTER, ", ".join(np.array(self.joint_names)[self._rejections >= self.RESET_AFTER]))
            self._restart()
            return False
        informed &= ~disagrees
        if not np.any(informed):
            return False
        known = informed & (given.sides != UNKNOWN)
        weight = np.where(known, information, 0.0)
        self._information += weight[:, None, None] * row[:, :, None] * row[:, None, :]
        self._vector += (weight * measured)[:, None] * row
        within = informed & (given.sides == UNKNOWN)
        self._within_information += np.where(within, information, 0.0)
        self._within_vector += np.where(within, information * measured, 0.0)
        self.observed |= informed
        self.frames += 1
        current = self.model()
        return self._republication.due(np.concatenate([current.offsets, current.play]),
                                       np.concatenate([current.offset_sigmas, current.play_sigmas]))

    @property
    def observed_joints(self) -> list[str]:
        """Joints whose calibration rests on images, not only on the prior."""
        return [name for name, seen in zip(self.joint_names, self.observed) if seen]


def _blocks(covariance: np.ndarray, n: int) -> np.ndarray:
    """(n, 2, 2) each joint's (offset, play) block of a (2n, 2n) covariance, offsets then play."""
    rows = np.arange(n)
    return np.stack([np.stack([covariance[rows, rows], covariance[rows, n + rows]], axis=1),
                     np.stack([covariance[n + rows, rows], covariance[n + rows, n + rows]], axis=1)], axis=1)


class Republication:
    """When an estimate of the calibration is worth publishing again: the first time, and after a
    value moved by SHARE of its sigma or a sigma shrank by SHARE since the last publication."""

    SHARE = 0.25

    def __init__(self):
        self._published: tuple[np.ndarray, np.ndarray] | None = None

    def due(self, mean: np.ndarray, sigma: np.ndarray) -> bool:
        if self._published is not None:
            moved = np.abs(mean - self._published[0]) > self.SHARE * self._published[1]
            sharper = sigma < (1 - self.SHARE) * self._published[1]
            if not np.any(moved | sharper):
                return False
        self._published = (np.array(mean, float), np.array(sigma, float))
        return True

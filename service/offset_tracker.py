"""The encoder offsets the estimator keeps across frames (fidex.service.estimator_service)."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.solve.estimator import FAILED, FrameEstimate

log = logging.getLogger(__name__)


class OffsetTracker:
    """The encoder offsets across frames (rad, true = reading + offset), one Gaussian per joint.

    Each frame with encoders is estimated with the current offsets as its prior, and its
    posterior marginals become the next prior, joint by joint, where the frame added at least
    MIN_INFORMATION_GAIN of the prior's information: what a frame adds to a joint it does not see
    comes from the weak joint prior and the limits, which every frame repeats. Frames of one pose
    share their errors (the play, the boards' mounting), so no sigma goes below
    `sigma_floor_rad`. A frame whose offsets disagree with the prior beyond GATE_SIGMAS is not
    fused (a wrong minimum); RESET_AFTER such frames in a row mean the calibration itself changed
    (re-homing), and the tracker restarts from the configured prior.
    """

    MIN_INFORMATION_GAIN = 0.2
    GATE_SIGMAS = 5.0
    RESET_AFTER = 5

    def __init__(self, joint_names: tuple[str, ...], config: EstimatorConfig, sigma_floor_rad: float):
        self.joint_names = joint_names
        self._config = config
        self._floor = sigma_floor_rad
        self._restart()

    def _restart(self) -> None:
        self.mean = np.array(self._config.offset_prior_mean_rad, float)
        self.sigma = np.array(self._config.offset_prior_sigma_rad, float)
        self.observed = np.zeros(len(self.joint_names), bool)  # some fused frame informed the joint
        self.frames = 0
        self._rejections = 0
        self._republication = Republication()

    def frame_config(self, config: EstimatorConfig) -> EstimatorConfig:
        """`config` with the current offsets as the prior of the next frame."""
        return replace(config, offset_prior_mean_rad=tuple(self.mean.tolist()),
                       offset_prior_sigma_rad=tuple(self.sigma.tolist()))

    def update(self, estimate: FrameEstimate) -> bool:
        """Fuse one frame's offsets (estimated with frame_config's prior); whether the fused
        offsets changed enough to be republished."""
        if estimate.status == FAILED or estimate.offsets is None:
            return False
        mean = np.array([estimate.offsets[n] for n in self.joint_names])
        sigma = np.maximum([estimate.offset_sigmas[n] for n in self.joint_names], 1e-12)
        gain = (self.sigma / sigma) ** 2 - 1
        informed = gain > self.MIN_INFORMATION_GAIN
        if not np.any(informed):
            return False
        # What the frame alone said (posterior with the prior divided out) against the prior.
        information = np.where(informed, gain, 1.0) / self.sigma**2
        frame_mean = (mean / sigma**2 - self.mean / self.sigma**2) / information
        innovation = (frame_mean - self.mean) / np.sqrt(self.sigma**2 + 1 / information)
        if np.any(np.abs(innovation[informed]) > self.GATE_SIGMAS):
            self._rejections += 1
            if self._rejections >= self.RESET_AFTER:
                log.warning("%d frames in a row disagree with the encoder offsets: restarting their estimate",
                            self._rejections)
                self._restart()
            return False
        self._rejections = 0
        self.mean = np.where(informed, mean, self.mean)
        self.sigma = np.where(informed, np.maximum(sigma, self._floor), self.sigma)
        self.observed |= informed
        self.frames += 1
        return self._republication.due(self.mean, self.sigma)

    def current(self) -> tuple[dict[str, float], dict[str, float]] | None:
        if self.frames == 0:
            return None
        return dict(zip(self.joint_names, self.mean.tolist())), dict(zip(self.joint_names, self.sigma.tolist()))

    @property
    def observed_joints(self) -> list[str]:
        """Joints whose offsets rest on images, not only on the prior."""
        return [name for name, seen in zip(self.joint_names, self.observed) if seen]


class Republication:
    """When an estimate of offsets is worth publishing again: the first time, and after an offset
    moved by SHARE of its sigma or a sigma shrank by SHARE since the last publication."""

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

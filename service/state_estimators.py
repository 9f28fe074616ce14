"""How the estimator daemon turns frames into states: each frame alone, or through the fixed-lag smoother.

Both take a stamped frame and the encoder readings at its capture time, and keep the encoder
calibration the daemon publishes:

- `PerFrameEstimator` (`fidex serve --smooth off`): every frame solved alone with the calibration
  so far and the sides of the play, its offsets and play fused across frames by a
  RunningCalibration (fidex_graph.solve.running_calibration);
- `FixedLagEstimator` (`--smooth fixed-lag`, the default): fidex_graph's TrackingPipeline, whose
  smoother carries the camera, the offsets and the gear play from frame to frame, and looks
  again for markers where the track expects them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.solve.estimator import FAILED
from fidex_graph.solve.pipeline import FramePipeline, FrameResult, TrackingPipeline
from fidex_graph.solve.running_calibration import Republication, RunningCalibration
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robots import Robot
from fidex.service.frame_sources import Frame

SMOOTHING = ("fixed-lag", "off")
# A joint's offset counts as informed by images once its sigma is under this share of the prior's.
INFORMED_SIGMA_SHARE = 0.5


@dataclass(frozen=True)
class Calibration:
    """The encoder calibration in use: true angle = reading + offset - play * side (rad)."""

    offsets: dict[str, float]
    offset_sigmas: dict[str, float]
    frames: int  # frames with readings that went into it
    observed_joints: list[str]  # joints whose offsets images informed, not only the prior
    play: dict[str, float] | None = None
    play_sigmas: dict[str, float] | None = None


class PerFrameEstimator:
    smoothed = False
    lag_s = None

    def __init__(self, robot: Robot, camera: CameraIntrinsics | None, config: EstimatorConfig,
                 tracking: TrackerConfig, offset_sigma_floor_rad: float, refinement: str,
                 objects: Sequence[ObjectSpec] = ()):
        self._pipeline = FramePipeline(robot, camera, config, refinement, objects)
        self._calibration = RunningCalibration(robot.model.joint_names, config, tracking, offset_sigma_floor_rad)

    def process(self, frame: Frame, readings: dict[str, float] | None) -> tuple[FrameResult, bool]:
        """The frame's result, and whether the calibration changed enough to be republished."""
        if readings is None:
            return self._pipeline.process(frame.image), False
        result = self._pipeline.process(frame.image, readings, self._calibration.frame_readings(readings))
        return result, self._calibration.update(result.estimate)

    def calibration(self) -> Calibration | None:
        fused = self._calibration
        if fused.frames == 0:
            return None
        current, names = fused.model(), fused.joint_names
        return Calibration(dict(zip(names, current.offsets.tolist())), dict(zip(names, current.offset_sigmas.tolist())),
                           fused.frames, fused.observed_joints, dict(zip(names, current.play.tolist())),
                           dict(zip(names, current.play_sigmas.tolist())))


class FixedLagEstimator:
    smoothed = True

    def __init__(self, robot: Robot, camera: CameraIntrinsics | None, config: EstimatorConfig,
                 tracking: TrackerConfig, refinement: str, guided: bool = True, objects: Sequence[ObjectSpec] = ()):
        self._robot, self._camera, self._config, self._tracking = robot, camera, config, tracking
        self._refinement, self._guided, self._objects = refinement, guided, tuple(objects)
        self._pipeline: TrackingPipeline | None = None  # made at the first frame, which gives the image size
        self._calibration: Calibration | None = None
        self._frames = 0
        self._republication = Republication()
        self.lag_s = tracking.lag_s

    def process(self, frame: Frame, readings: dict[str, float] | None) -> tuple[FrameResult, bool]:
        if self._pipeline is None:
            height, width = frame.image.shape[:2]
            self._pipeline = TrackingPipeline(self._robot, self._camera, (width, height), self._config,
                                              self._tracking, self._refinement, self._guided, self._objects)
        result = self._pipeline.process_at(frame.image, frame.stamp, readings)
        estimate = result.estimate
        if readings is None or estimate.status == FAILED or estimate.offsets is None:
            return result, False
        self._frames += 1
        names = self._robot.model.joint_names
        prior = dict(zip(names, self._config.offset_prior_sigma_rad))
        self._calibration = Calibration(dict(estimate.offsets), dict(estimate.offset_sigmas), self._frames,
                                        [n for n in names if estimate.offset_sigmas[n] < INFORMED_SIGMA_SHARE * prior[n]],
                                        dict(estimate.play), dict(estimate.play_sigmas))
        return result, self._republication.due(np.array(list(estimate.offsets.values())),
                                               np.array(list(estimate.offset_sigmas.values())))

    def calibration(self) -> Calibration | None:
        return self._calibration

"""One image in, one estimate out: detection -> board observations -> graph."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from fidex_graph.board_observation import group_by_board
from fidex_graph.camera import CameraIntrinsics, CameraError
from fidex_graph.config import EstimatorConfig
from fidex_graph.detection import detect_markers, make_detector
from fidex_graph.estimator import FrameEstimate, estimate_frame
from fidex_graph.robots import Robot


@dataclass(frozen=True)
class FrameResult:
    estimate: FrameEstimate
    markers_detected: int  # every marker of the dictionary found, spec or not
    detect_ms: float
    total_ms: float


class FramePipeline:
    """Holds what is reused across frames: robot, intrinsics, detector and settings."""

    def __init__(self, robot: Robot, camera: CameraIntrinsics | None, config: EstimatorConfig = EstimatorConfig(),
                 refinement: str = "contour"):
        self.robot = robot
        self.camera = camera
        self.config = config
        self._detector = make_detector(robot.spec, refinement)

    def process(self, image: np.ndarray, encoders: dict[str, float] | None = None) -> FrameResult:
        start = time.perf_counter()
        height, width = image.shape[:2]
        if self.camera is not None and (self.camera.width, self.camera.height) != (width, height):
            raise CameraError(f"image is {width}x{height} but the camera was calibrated at "
                              f"{self.camera.width}x{self.camera.height}")
        detections = detect_markers(self._detector, image)
        detect_ms = (time.perf_counter() - start) * 1e3
        undistorting = self.camera if self.camera is not None else CameraIntrinsics.pinhole(1.0, width, height)
        observations = group_by_board(self.robot.spec, detections, undistorting)
        estimate = estimate_frame(self.robot.model, observations, self.camera, (width, height), encoders, self.config)
        return FrameResult(estimate, len(detections), detect_ms, (time.perf_counter() - start) * 1e3)

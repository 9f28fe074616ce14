"""Images in, estimates out: detection -> board observations -> graph.

`FramePipeline` estimates each image on its own. `TrackingPipeline` feeds stamped frames, in
time order, to the fixed-lag tracker (fidex_graph.solve.tracker), and before each one asks the
tracker where the boards should be, to look again for markers the detector missed there
(fidex_graph.vision.guided_detection).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fidex_graph.vision.board_observation import BoardObservation, group_by_board, group_by_object
from fidex_graph.vision.camera import CameraError, CameraIntrinsics
from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.vision.detection import MarkerDetection, detect_markers, make_detector
from fidex_graph.graph.reading_model import FrameReadings
from fidex_graph.solve.estimator import FrameEstimate, estimate_frame
from fidex_graph.vision.guided_detection import expected_markers, guided_detect
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robots import Robot
from fidex_graph.solve.tracker import FixedLagTracker, TrackedFrame


@dataclass(frozen=True)
class ImageObservations:
    """What one image shows of the exoskeleton."""

    detections: list[MarkerDetection]  # every marker of the dictionary found, spec or not
    observations: list[BoardObservation]  # the spec's markers by board, corners undistorted
    image_size: tuple[int, int]  # width, height (px)
    detect_ms: float
    objects: dict[str, tuple[ObjectSpec, list[BoardObservation]]] = field(default_factory=dict)  # those seen, by name


@dataclass(frozen=True)
class FrameResult:
    estimate: FrameEstimate
    markers_detected: int  # every marker of the dictionary found, spec or not
    detect_ms: float  # detection, guided detection included
    total_ms: float
    guided_markers: int = 0  # of those, found by guided detection
    observations: tuple[BoardObservation, ...] = ()  # what the estimate was solved from (undistorted px)


class FramePipeline:
    """Holds what is reused across frames: robot, intrinsics, detector and settings."""

    def __init__(self, robot: Robot, camera: CameraIntrinsics | None, config: EstimatorConfig | None = None,
                 refinement: str = "contour", objects: Sequence[ObjectSpec] = ()):
        self.robot = robot
        self.camera = camera
        self.config = config or EstimatorConfig.for_robot(robot)  # the robot's offset priors (robot.toml)
        self.detector = make_detector(robot.spec, refinement)
        self.objects = tuple(objects)  # located in each image too (fidex_graph.model.objects.load_objects)

    def observe(self, image: np.ndarray) -> ImageObservations:
        """Detect the markers of one BGR or grey image and sort them onto the boards."""
        start = time.perf_counter()
        height, width = image.shape[:2]
        if self.camera is not None and (self.camera.width, self.camera.height) != (width, height):
            raise CameraError(f"image is {width}x{height} but the camera was calibrated at "
                              f"{self.camera.width}x{self.camera.height}")
        detections = detect_markers(self.detector, image)
        objects = group_by_object(self.objects, detections, self._undistorting((width, height))) if self.objects else {}
        return ImageObservations(detections, self._grouped(detections, (width, height)), (width, height),
                                 (time.perf_counter() - start) * 1e3, objects)

    def estimate(self, seen: ImageObservations, encoders: dict[str, float] | None = None,
                 known: FrameReadings | None = None) -> FrameResult:
        """The image's estimate; `known` what a caller following the readings knows (estimate_frame)."""
        estimate = estimate_frame(self.robot.model, seen.observations, self.camera, seen.image_size, encoders,
                                  self.config, known, seen.objects)
        return FrameResult(estimate, len(seen.detections), seen.detect_ms, seen.detect_ms + estimate.estimate_ms,
                           observations=tuple(seen.observations))

    def process(self, image: np.ndarray, encoders: dict[str, float] | None = None,
                known: FrameReadings | None = None) -> FrameResult:
        return self.estimate(self.observe(image), encoders, known)

    def _grouped(self, detections: list[MarkerDetection], image_size: tuple[int, int]) -> list[BoardObservation]:
        return group_by_board(self.robot.spec, detections, self._undistorting(image_size))

    def _undistorting(self, image_size: tuple[int, int]) -> CameraIntrinsics:
        return self.camera if self.camera is not None else CameraIntrinsics.pinhole(1.0, *image_size)


class TrackingPipeline(FramePipeline):
    """Stamped frames in time order through the fixed-lag tracker, with guided detection."""

    def __init__(self, robot: Robot, camera: CameraIntrinsics | None, image_size: tuple[int, int],
                 config: EstimatorConfig | None = None, tracking: TrackerConfig = TrackerConfig(),
                 refinement: str = "contour", guided: bool = True, objects: Sequence[ObjectSpec] = ()):
        super().__init__(robot, camera, config, refinement, objects)
        self.tracker = FixedLagTracker(robot.model, camera, image_size, self.config, tracking)
        self.guided = guided

    def process_at(self, image: np.ndarray, stamp: float, encoders: dict[str, float] | None = None) -> FrameResult:
        """One frame captured at `stamp` (s), after every frame before it."""
        return self.track(image, stamp, self.observe(image), encoders)

    def track(self, image: np.ndarray, stamp: float, seen: ImageObservations,
              encoders: dict[str, float] | None = None) -> FrameResult:
        """process_at with the first pass's detections already made (`observe` may run ahead, in
        another thread: it holds no state of the track)."""
        seen, guided = self.look_again(image, stamp, seen)
        self.last_observations = seen.observations  # what went into the track, guided markers included
        self.last_objects = seen.objects
        estimate = self.tracker.update(TrackedFrame(stamp, seen.observations, encoders, seen.objects))
        return FrameResult(estimate, len(seen.detections), seen.detect_ms, seen.detect_ms + estimate.estimate_ms,
                           guided, tuple(seen.observations))

    def look_again(self, image: np.ndarray, stamp: float, seen: ImageObservations) -> tuple[ImageObservations, int]:
        """`seen` with the markers guided detection finds where the track expects them; how many."""
        predicted = self.tracker.predict(stamp) if self.guided else None
        if predicted is None:
            return seen, 0
        start = time.perf_counter()
        base_T_camera, angles = predicted
        camera = self.camera or CameraIntrinsics.pinhole(self.tracker.focal_px(), *seen.image_size)
        expected = expected_markers(self.robot.spec, self.robot.model, camera, base_T_camera, angles)
        extra = guided_detect(self.detector, image, expected, seen.detections)
        if not extra:
            return seen, 0
        detections = seen.detections + extra
        return ImageObservations(detections, self._grouped(detections, seen.image_size), seen.image_size,
                                 seen.detect_ms + (time.perf_counter() - start) * 1e3, seen.objects), len(extra)

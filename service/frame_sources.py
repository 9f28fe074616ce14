"""Where `fidex serve` gets its frames: an OpenCV VideoCapture or an in-process simulated arm."""

from __future__ import annotations

import os
import time
from abc import ABC, abstractmethod

import cv2
import numpy as np

from fidex_graph.camera import CameraIntrinsics
from fidex_graph.robots import Robot

SIM_SOURCE = "sim"


class SourceError(RuntimeError):
    """The camera source cannot be opened or does not match its intrinsics."""


# ------------------------------------------------------------------ frame sources


class FrameSource(ABC):
    """Where images come from. `camera` is the intrinsics of its images, None when unknown."""

    camera: CameraIntrinsics | None

    @abstractmethod
    def read(self) -> np.ndarray | None:
        """The next BGR uint8 image (blocking until it arrives), or None when the source has ended."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VideoSource(FrameSource):
    """An OpenCV VideoCapture: a device index ("0"), a video file, or a stream URL."""

    def __init__(self, spec: str, camera: CameraIntrinsics | None):
        self.camera = camera
        target = int(spec) if spec.isdigit() else spec
        # OpenCV reports a failed open through its own stderr warnings; the SourceError says it once.
        level = cv2.utils.logging.getLogLevel()
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
        try:
            self._capture = cv2.VideoCapture(target)
            opened = self._capture.isOpened()
            ok, self._first = self._capture.read() if opened else (False, None)
        except cv2.error as err:
            raise SourceError(f"camera source {spec!r}: {err.err}") from None
        finally:
            cv2.utils.logging.setLogLevel(level)
        if not opened or not ok:
            self._capture.release()
            hint = " (no such file)" if isinstance(target, str) and "://" not in target and not os.path.exists(target) \
                else ""
            raise SourceError(f"camera source {spec!r}{hint}: OpenCV could not "
                              f"{'read a frame from' if opened else 'open'} it")
        height, width = self._first.shape[:2]
        if camera is not None and (camera.width, camera.height) != (width, height):
            self._capture.release()
            raise SourceError(f"camera source {spec!r} gives {width}x{height} images but the camera file is "
                              f"calibrated at {camera.width}x{camera.height}")

    def read(self) -> np.ndarray | None:
        if self._first is not None:
            frame, self._first = self._first, None
            return frame
        ok, frame = self._capture.read()
        return frame if ok else None

    def close(self) -> None:
        self._capture.release()


class SimSource(FrameSource):
    """An in-process simulated SO-100 (service.sim.sample_world), rendered at each read. Its physics
    advances by the wall time between reads (at most MAX_STEP_S), so the arm moves as commanded.

    A `camera` with a shorter focal length than sample_world's default (900 px) brings the camera
    closer in proportion, so the markers keep the pixel size they have in the default scenes."""

    MAX_STEP_S = 0.5
    DEFAULT_FOCAL_PX = 900.0  # sample_world's camera, at DEFAULT_DISTANCE_M
    DEFAULT_DISTANCE_M = (0.45, 0.8)

    def __init__(self, robot: Robot, rng: np.random.Generator, camera: CameraIntrinsics | None = None):
        from service.sim import sample_world  # MuJoCo is only needed for this source

        scale = 1.0 if camera is None else camera.camera_matrix[0, 0] / self.DEFAULT_FOCAL_PX
        self.world = sample_world(robot, rng, camera, distance_range=tuple(d * scale for d in self.DEFAULT_DISTANCE_M))
        self.camera = self.world.camera
        self._last_read: float | None = None

    def read(self) -> np.ndarray:
        now = time.perf_counter()
        if self._last_read is not None:
            self.world.step(min(now - self._last_read, self.MAX_STEP_S))
        self._last_read = now
        return self.world.render()

    def close(self) -> None:
        self.world.close()


def open_source(spec: str, robot: Robot, camera: CameraIntrinsics | None, rng: np.random.Generator,
                sim_camera: CameraIntrinsics | None = None) -> FrameSource:
    """`sim` for the simulated world (its own intrinsics, `sim_camera` or sample_world's default),
    anything else for OpenCV."""
    if spec == SIM_SOURCE:
        return SimSource(robot, rng, sim_camera)
    return VideoSource(spec, camera)

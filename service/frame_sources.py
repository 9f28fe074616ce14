"""Where `fidex serve` gets its frames: an OpenCV VideoCapture, an in-process simulated arm, or a
camera publishing on Zenoh (`fidex sim`, or any program that speaks fidex.image/1)."""

from __future__ import annotations

import logging
import math
import os
import re
import threading
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass

import cv2
import numpy as np
import zenoh

from fidex_graph.vision.camera import CameraError, CameraIntrinsics
from fidex_graph.vision.opencv_compat import opencv_log_silenced
from fidex_graph.model.robots import Robot
from fidex.service import protocol
from fidex.service.protocol import CameraInfoMessage, ProtocolError
from fidex.service.sim_loading import SimUnavailable, load_sim

SIM_SOURCE = "sim"
ZENOH_SOURCE = "zenoh"

log = logging.getLogger(__name__)


class SourceError(RuntimeError):
    """The camera source cannot be opened or does not match its intrinsics."""


# ------------------------------------------------------------------ frame sources


@dataclass(frozen=True)
class Frame:
    image: np.ndarray  # BGR uint8 (height, width, 3)
    stamp: float  # s, UNIX time the image was captured (as near as the source knows)


class FrameSource(ABC):
    """Where images come from. `camera` is the intrinsics of its images, None when unknown."""

    camera: CameraIntrinsics | None

    @abstractmethod
    def read(self) -> Frame | None:
        """The next frame (blocking until it arrives), or None when the source has ended."""

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class VideoSource(FrameSource):
    """An OpenCV VideoCapture: a device index ("0"), a video file, or a stream URL.

    A device's or a stream's frames are stamped when they are read; a file's by the video's own
    clock from the first read, so the tracker's motion model sees the recording's frame interval,
    not the decoding speed."""

    def __init__(self, spec: str, camera: CameraIntrinsics | None):
        self.camera = camera
        target = int(spec) if spec.isdigit() else spec
        self._is_file = isinstance(target, str) and "://" not in target and os.path.isfile(target)
        # OpenCV reports a failed open through its own stderr warnings; the SourceError says it once.
        try:
            with opencv_log_silenced():
                self._capture = cv2.VideoCapture(target)
                opened = self._capture.isOpened()
                ok, self._first = self._capture.read() if opened else (False, None)
            self._first_stamp = time.time()
            self._first_position_ms = self._capture.get(cv2.CAP_PROP_POS_MSEC) if ok else 0.0
        except cv2.error as err:
            raise SourceError(f"camera source {spec!r}: {err.err}") from None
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

    def read(self) -> Frame | None:
        if self._first is not None:
            frame, self._first = self._first, None
            return Frame(frame, self._first_stamp)
        ok, frame = self._capture.read()
        if not ok:
            return None
        if self._is_file:  # the frame's own position in the video (ms), which OpenCV gives after the read
            position_ms = self._capture.get(cv2.CAP_PROP_POS_MSEC) - self._first_position_ms
            return Frame(frame, self._first_stamp + position_ms / 1e3)
        return Frame(frame, time.time())

    def close(self) -> None:
        self._capture.release()


class SimSource(FrameSource):
    """An in-process simulated SO-100 (fidex.service.sim.sample_world), rendered at each read. Its physics
    advances by the wall time between reads (at most MAX_STEP_S), so the arm moves as commanded.

    The camera's distance scales with its focal length (fidex.service.sim.sample_world_at_scale)."""

    MAX_STEP_S = 0.5

    def __init__(self, robot: Robot, rng: np.random.Generator, camera: CameraIntrinsics | None = None):
        try:  # MuJoCo is only needed for this source
            self.world = load_sim().sample_world_at_scale(robot, rng, camera)
        except SimUnavailable as err:
            raise SourceError(f"camera source {SIM_SOURCE!r}: {err}") from None
        self.camera = self.world.camera
        self._last_read: float | None = None

    def read(self) -> Frame:
        now = time.perf_counter()
        if self._last_read is not None:
            self.world.step(min(now - self._last_read, self.MAX_STEP_S))
        self._last_read = now
        return Frame(self.world.render(), time.time())

    def close(self) -> None:
        self.world.close()


def camera_info(session: zenoh.Session, robot: str, timeout_s: float = 1.0) -> CameraIntrinsics | None:
    """The intrinsics a Zenoh camera answers on `fidex/<robot>/camera/info`; None when none answers
    within `timeout_s`, SourceError when the answer is malformed."""
    key = protocol.camera_info_key(robot)
    replies = [r.ok for r in session.get(key, timeout=timeout_s) if r.ok is not None]
    if not replies:
        return None
    try:
        info = CameraInfoMessage.from_json(replies[0].payload.to_bytes())
        return CameraIntrinsics(info.camera_matrix, info.distortion, info.width, info.height)
    except (ProtocolError, CameraError) as err:
        raise SourceError(f"the camera's intrinsics on {key}: {err}") from None


class ZenohSource(FrameSource):
    """Frames on `fidex/<robot>/camera/image` (raw BGR8 with an ImageHeader attachment), intrinsics
    from the camera's `fidex/<robot>/camera/info` queryable unless `camera` is given.

    read() returns the newest frame not yet read (older ones are dropped: the estimator wants the
    present, not a backlog) and None once `stop` is set. A camera whose liveliness token
    `fidex/<robot>/alive/camera` goes, or whose frames stop for STALL_S, is logged and waited
    for. A frame stamped no later than the last one taken is dropped as stale (a replay, or a
    late duplicate), so no state is ever made from it.
    """

    POLL_S = 0.1  # how often a waiting read() looks at `stop`
    STALL_S = 2.0  # say so when no frame has come for this long

    def __init__(self, session: zenoh.Session, robot: str, camera: CameraIntrinsics | None, stop: threading.Event,
                 timeout_s: float = 10.0):
        self._robot, self._stop = robot, stop
        self._arrived = threading.Condition()
        self._latest: Frame | None = None
        self._last_stamp = -math.inf  # capture stamp of the newest frame taken (UNIX s)
        self._gone = False
        self._problems = 0
        self._problem_kinds: set[str] = set()
        self.camera = camera if camera is not None else self._query_camera(session, timeout_s)
        self._subscriber = session.declare_subscriber(protocol.camera_image_key(robot), self._on_frame)
        self._liveliness = session.liveliness().declare_subscriber(protocol.camera_alive_key(robot),
                                                                   self._on_alive, history=True)

    def _query_camera(self, session: zenoh.Session, timeout_s: float) -> CameraIntrinsics:
        deadline = time.monotonic() + timeout_s
        while (camera := camera_info(session, self._robot, min(1.0, timeout_s))) is None:  # it may be starting
            if time.monotonic() > deadline or self._stop.is_set():
                raise SourceError(f"no camera answered on {protocol.camera_info_key(self._robot)} within "
                                  f"{timeout_s:g} s (is `fidex sim` running?)")
            self._stop.wait(0.2)
        return camera

    def _on_frame(self, sample) -> None:
        try:
            header, image = protocol.received_frame(sample)
            if (header.width, header.height) != (self.camera.width, self.camera.height):
                raise ProtocolError(f"a {header.width}x{header.height} frame from a camera calibrated at "
                                    f"{self.camera.width}x{self.camera.height}")
            with self._arrived:
                if header.stamp <= self._last_stamp:
                    raise ProtocolError(f"a stale frame (seq {header.seq}, stamped {self._last_stamp - header.stamp:.3f} s "
                                        "before the last one taken)")
                self._last_stamp = header.stamp
                self._latest = Frame(image, header.stamp)
                self._arrived.notify_all()
        except ProtocolError as err:
            self._problems += 1
            kind = re.sub(r"\d+", "#", str(err))[:60]  # one line per kind of problem, and every tenfold count
            first = kind not in self._problem_kinds and len(self._problem_kinds) < 20
            self._problem_kinds.add(kind)
            if first or self._problems in (10, 100, 1000) or self._problems % 10_000 == 0:
                log.warning("dropped a frame on %s (%d so far): %s", protocol.camera_image_key(self._robot),
                            self._problems, err)

    def _on_alive(self, sample) -> None:
        with self._arrived:
            self._gone = sample.kind == zenoh.SampleKind.DELETE
            self._arrived.notify_all()
        log.log(logging.WARNING if self._gone else logging.INFO, "the camera on %s %s",
                protocol.camera_image_key(self._robot), "has gone: waiting for it" if self._gone else "is up")

    def read(self) -> Frame | None:
        waited_since, said = time.monotonic(), False
        with self._arrived:
            while self._latest is None:
                if self._stop.is_set():
                    return None
                if not said and not self._gone and time.monotonic() - waited_since > self.STALL_S:
                    log.warning("no frame on %s for %.0f s", protocol.camera_image_key(self._robot), self.STALL_S)
                    said = True
                self._arrived.wait(self.POLL_S)
            frame, self._latest = self._latest, None
        if said:
            log.warning("frames on %s again", protocol.camera_image_key(self._robot))
        return frame

    def close(self) -> None:
        self._liveliness.undeclare()
        self._subscriber.undeclare()


def open_source(spec: str, robot: Robot, camera: CameraIntrinsics | None, rng: np.random.Generator,
                sim_camera: CameraIntrinsics | None = None, session: zenoh.Session | None = None,
                stop: threading.Event | None = None) -> FrameSource:
    """`sim` for an in-process simulated world (its own intrinsics, `sim_camera` or sample_world's
    default), `zenoh` for frames on the Zenoh `session` (until `stop`), anything else for OpenCV."""
    if spec == SIM_SOURCE:
        return SimSource(robot, rng, sim_camera)
    if spec == ZENOH_SOURCE:
        if session is None:
            raise SourceError("the zenoh camera source needs a Zenoh session")
        return ZenohSource(session, robot.name, camera, stop or threading.Event())
    return VideoSource(spec, camera)

"""The estimator daemon behind `fidex serve`: camera frames in, robot state out on Zenoh.

Per frame: take the next image, pair it with the encoder readings interpolated at its capture
time if a reading is fresh, estimate it (fidex.service.state_estimators: through the fixed-lag
smoother, or alone), publish a StateMessage on `fidex/<robot>/state` and, when the calibration
estimate moved, an OffsetsMessage on `fidex/<robot>/offsets`. The service
also holds the liveliness token `fidex/<robot>/alive/estimator` and answers the queryables
`state/latest` and `calibrate` (docs/protocol.md).

Time: stamps on the wire are UNIX seconds (time.time()); ages and latencies are measured on
time.perf_counter() within this process, except the encoder delivery latency, which compares
the actuator's stamp with this host's clock.
"""

from __future__ import annotations

import contextlib
import logging
import statistics
import threading
import time
from collections import Counter, deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import zenoh

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robots import Robot
from fidex.service import protocol
from fidex.service.frame_sources import FrameSource
from fidex.service.protocol import (EncoderMessage, ErrorMessage, ObjectMessage, OffsetsMessage, ProtocolError,
                                    StateMessage)
from fidex.service.zenoh_camera import ZenohCamera
from fidex.service.ros2 import (JOINT_STATE_TYPE_HASH, POSE_TYPE_HASH, TYPE_HASH_NOT_SUPPORTED, JointStatePublisher,
                                PosePublisher, object_topic)
from fidex.service.state_estimators import SMOOTHING, Calibration, FixedLagEstimator, PerFrameEstimator

log = logging.getLogger(__name__)

# ------------------------------------------------------------------ encoders


@dataclass(frozen=True)
class ReceivedReading:
    message: EncoderMessage
    arrival_s: float  # time.perf_counter() when it arrived
    delivery_ms: float  # the message's stamp to its arrival, by this host's wall clock


class LatestEncoders:
    """The recent encoder readings of the robot's joints, filled from Zenoh's callback thread."""

    def __init__(self, joint_names: tuple[str, ...], history: int = 1000, recent: int = 200):
        self._joints = joint_names
        self._latest: ReceivedReading | None = None
        self._rejected: set[str] = set()
        self._delivery_ms: deque[float] = deque(maxlen=history)
        self._recent: deque[tuple[float, np.ndarray]] = deque(maxlen=recent)  # (stamp s, positions rad)
        self._lock = threading.Lock()  # the deques are appended here and read by the frame loop

    def on_sample(self, sample: zenoh.Sample) -> None:
        arrival_wall, arrival = time.time(), time.perf_counter()
        try:
            message = EncoderMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            self._reject(f"malformed encoder message ({err})")
            return
        if set(message.positions) != set(self._joints):
            self._reject(f"encoder message names {sorted(message.positions)}, the robot has {sorted(self._joints)}")
            return
        delivery_ms = (arrival_wall - message.stamp) * 1e3
        with self._lock:
            self._delivery_ms.append(delivery_ms)
            self._recent.append((message.stamp, np.array([message.positions[n] for n in self._joints])))
        self._latest = ReceivedReading(message, arrival, delivery_ms)  # one reference swap: safe under the GIL

    def fresh(self, at_s: float, max_age_s: float) -> ReceivedReading | None:
        """The latest reading if it arrived at most `max_age_s` before `at_s` (perf_counter s)."""
        latest = self._latest
        return latest if latest is not None and at_s - latest.arrival_s <= max_age_s else None

    def at(self, stamp: float, reading: ReceivedReading) -> dict[str, float]:
        """The readings at `stamp` (UNIX s, an image's capture time): interpolated between the two
        around it, the nearest one when `stamp` lies outside those kept, or `reading` itself
        when no kept reading is within MAX_INTERPOLATION_GAP_S of `stamp` (clocks that disagree)."""
        with self._lock:
            recent = list(self._recent)
        stamps = np.array([s for s, _ in recent])
        if not len(stamps) or np.min(np.abs(stamps - stamp)) > MAX_INTERPOLATION_GAP_S:
            return dict(reading.message.positions)
        positions = interpolated(stamps, np.array([p for _, p in recent]), stamp)
        return dict(zip(self._joints, positions.tolist()))

    def recent_delivery_ms(self) -> list[float]:
        """Delivery latencies (ms) of the most recent readings, oldest first."""
        with self._lock:
            return list(self._delivery_ms)

    def _reject(self, problem: str) -> None:
        if problem not in self._rejected:  # once per kind of problem, not at 50 Hz
            self._rejected.add(problem)
            log.warning("ignoring %s", problem)


# A frame is paired with readings interpolated at its capture time when one lies this close to it (s).
MAX_INTERPOLATION_GAP_S = 0.05


def interpolated(stamps: np.ndarray, positions: np.ndarray, stamp: float) -> np.ndarray:
    """Positions (n,) at `stamp` from readings (k, n) at `stamps` (k,): linear between the two
    around it, the first or last outside them. A moving joint turns ~0.5 deg in the 10 ms between
    readings at 100 Hz, five times the sigma the smoother gives a reading."""
    order = np.argsort(stamps)
    stamps, positions = stamps[order], positions[order]
    return np.array([np.interp(stamp, stamps, column) for column in positions.T])


# ------------------------------------------------------------------ the service


@dataclass(frozen=True)
class ServiceSettings:
    # A reading that arrived longer than this before the image is not used for it (s).
    max_encoder_age_s: float = 0.1
    # Upper bound on the frame rate (Hz); None: as fast as frames arrive and are estimated.
    rate_hz: float | None = None
    # Log throughput and latencies every this many frames.
    log_every: int = 100
    # No offset or play sigma goes below this (rad) without smoothing: frames of one pose share the boards'
    # mounting errors.
    offset_sigma_floor_rad: float = 0.01
    # `fixed-lag`: frames through the fixed-lag smoother (fidex_graph.solve.tracker); `off`: each frame alone.
    smoothing: str = "fixed-lag"
    # The smoother's temporal model (camera motion, lag); its per-image sigmas are the EstimatorConfig's.
    tracking: TrackerConfig = TrackerConfig()
    # Look again where the track expects markers the detector missed (fidex_graph.vision.guided_detection).
    guided_detection: bool = True
    # Also publish every frame read as a Zenoh camera (fidex.service.zenoh_camera), for programs that
    # need the images themselves (`fidex calibrate --sweep`); needs the source's intrinsics.
    publish_frames: bool = False
    # Also publish joints as a ROS 2 JointState on this topic (rmw_zenoh keys); None: off.
    ros2_topic: str | None = None
    ros2_domain_id: int = 0
    ros2_type_hash: str = JOINT_STATE_TYPE_HASH

    def __post_init__(self):
        if not self.max_encoder_age_s > 0:
            raise ValueError("max_encoder_age_s must be positive")
        if self.rate_hz is not None and not self.rate_hz > 0:
            raise ValueError("rate_hz must be positive")
        if self.log_every < 1:
            raise ValueError("log_every must be at least 1")
        if not self.offset_sigma_floor_rad > 0:
            raise ValueError("offset_sigma_floor_rad must be positive")
        if self.smoothing not in SMOOTHING:
            raise ValueError(f"smoothing must be one of {', '.join(SMOOTHING)}, not {self.smoothing!r}")


class EstimatorService:
    """One robot's estimator on an open Zenoh session. Drive it with `step()` (one frame) or
    `run(stop_event)`; `close()` (or leaving the `with` block) undeclares everything it declared.
    The session and the source stay the caller's."""

    def __init__(self, session: zenoh.Session, robot: Robot, source: FrameSource, *,
                 config: EstimatorConfig | None = None, settings: ServiceSettings = ServiceSettings(),
                 refinement: str = "contour", view=None, objects: Sequence[ObjectSpec] = ()):
        config = config or EstimatorConfig.for_robot(robot)  # the robot's offset priors (robot.toml)
        self.robot = robot
        self.settings = settings
        self._source = source
        self._view = view  # a fidex.service.rerun_view.RerunView, logged after each state is published
        if settings.smoothing == "fixed-lag":
            self._estimator = FixedLagEstimator(robot, source.camera, config, settings.tracking, refinement,
                                                settings.guided_detection, objects)
        else:
            self._estimator = PerFrameEstimator(robot, source.camera, config, settings.tracking,
                                                settings.offset_sigma_floor_rad, refinement, objects)
        self._encoders = LatestEncoders(robot.model.joint_names)
        self._seq = 0
        self._offsets_seq = 0
        self._latest_state: str | None = None  # JSON, swapped whole: read by queryable threads
        self._latest_offsets: str | None = None
        self._window = _Window()
        with contextlib.ExitStack() as declared:
            name = robot.name
            self._state_publisher = declared.enter_context(_undeclaring(session.declare_publisher(
                protocol.state_key(name), encoding=protocol.encoding(StateMessage), express=True,
                congestion_control=zenoh.CongestionControl.DROP)))
            # One per object: the freshest pose matters, as the state's.
            self._object_publishers = {spec.name: declared.enter_context(_undeclaring(session.declare_publisher(
                protocol.object_key(name, spec.name), encoding=protocol.encoding(ObjectMessage), express=True,
                congestion_control=zenoh.CongestionControl.DROP))) for spec in objects}
            # Rare and stateful: never dropped under congestion.
            self._offsets_publisher = declared.enter_context(_undeclaring(session.declare_publisher(
                protocol.offsets_key(name), encoding=protocol.encoding(OffsetsMessage),
                congestion_control=zenoh.CongestionControl.BLOCK)))
            declared.enter_context(_undeclaring(session.declare_subscriber(
                protocol.encoders_key(name), self._encoders.on_sample)))
            declared.enter_context(_undeclaring(session.declare_queryable(
                protocol.latest_state_key(name), self._answer_latest_state, complete=True)))
            declared.enter_context(_undeclaring(session.declare_queryable(
                protocol.calibrate_key(name), self._answer_calibrate, complete=True)))
            self._camera_out = None
            if settings.publish_frames:
                if source.camera is None:
                    raise ValueError("publishing the frames needs the camera's intrinsics (--camera)")
                self._camera_out = ZenohCamera(session, name, source.camera)
                declared.callback(self._camera_out.close)
            self._ros2 = None
            self._ros2_objects: dict[str, PosePublisher] = {}
            if settings.ros2_topic is not None:
                self._ros2 = JointStatePublisher(session, settings.ros2_topic, settings.ros2_domain_id,
                                                 settings.ros2_type_hash)
                declared.callback(self._ros2.close)
                # Each object's pose beside the joints, under the same ROS 2 flags (Humble: no type hashes).
                hashless = settings.ros2_type_hash == TYPE_HASH_NOT_SUPPORTED
                for spec in objects:
                    publisher = PosePublisher(session, object_topic(spec.name), robot.model.root,
                                              settings.ros2_domain_id,
                                              TYPE_HASH_NOT_SUPPORTED if hashless else POSE_TYPE_HASH)
                    declared.callback(publisher.close)
                    self._ros2_objects[spec.name] = publisher
            declared.enter_context(_undeclaring(session.liveliness().declare_token(protocol.estimator_alive_key(name))))
            self._declared = declared.pop_all()
        log.info("estimator for %s up: publishing %s%s", name, protocol.state_key(name),
                 f", ROS 2 on {self._ros2.key}" if self._ros2 else "")

    # -------------------------------------------------------------- frames

    def step(self) -> StateMessage | None:
        """Read, estimate and publish one frame; None once the source has ended."""
        frame = self._source.read()
        if frame is None:
            return None
        arrival, stamp = time.perf_counter(), time.time()
        if self._camera_out is not None:
            self._camera_out.publish(frame.image, frame.stamp)
        reading = self._encoders.fresh(arrival, self.settings.max_encoder_age_s)
        readings = self._encoders.at(frame.stamp, reading) if reading else None
        result, calibration_changed = self._estimator.process(frame, readings)
        estimate = result.estimate
        calibration = self._estimator.calibration()
        angles = [estimate.joints[n] for n in self.robot.model.joint_names] if estimate.joints else None
        message = StateMessage(
            robot=self.robot.name, stamp=stamp, seq=self._seq, frame_latency_ms=(time.perf_counter() - arrival) * 1e3,
            status=estimate.status, reasons=list(estimate.reasons), joints=estimate.joints,
            joint_sigmas=estimate.joint_sigmas, base_T_camera=estimate.base_T_camera,
            base_T_link=self.robot.model.link_poses(np.array(angles)) if angles else {},
            offsets=calibration.offsets if calibration else None,
            offset_sigmas=calibration.offset_sigmas if calibration else None,
            encoder_age_ms=(arrival - reading.arrival_s) * 1e3 if reading else None,
            encoder_latency_ms=reading.delivery_ms if reading else None,
            unobserved_joints=list(estimate.unobserved_joints), boards=list(estimate.boards),
            smoothed=estimate.smoothed, predicted=estimate.predicted, lag_s=estimate.lag_s,
            play=calibration.play if calibration else None, capture_stamp=frame.stamp)
        payload = message.to_json()
        self._state_publisher.put(payload)
        published_ms = (time.perf_counter() - arrival) * 1e3
        for name, located in estimate.objects.items():
            self._publish_object(message, name, located)
            if name in self._ros2_objects:
                self._ros2_objects[name].publish(stamp, located.base_T_object, located.covariance)
        self._latest_state = payload
        if calibration_changed:
            self._publish_offsets(stamp, calibration)
        if self._ros2 is not None and estimate.joints:
            self._ros2.publish(stamp, estimate.joints)
        if self._view is not None:
            self._view.log_frame(self._seq, frame.image, result.observations, estimate, readings, stamp_s=frame.stamp)
        self._seq += 1
        self._window.add(published_ms, result.total_ms, estimate.status, reading is not None)
        if self._seq % self.settings.log_every == 0:
            self._log_progress()
        return message

    def run(self, stop_event: threading.Event) -> int:
        """Process frames until `stop_event` is set or the source ends; the number of frames done."""
        period = 1.0 / self.settings.rate_hz if self.settings.rate_hz else 0.0
        due = time.perf_counter()
        done = 0
        while not stop_event.is_set():
            if period:
                if stop_event.wait(max(0.0, due - time.perf_counter())):
                    break
                due = max(due + period, time.perf_counter())
            if self.step() is None:
                log.info("camera source ended after %d frames", done)
                break
            done += 1
        return done

    def _publish_object(self, state: StateMessage, name: str, located) -> None:
        rotation, translation = located.sigmas
        message = ObjectMessage(self.robot.name, name, state.stamp, state.seq, located.base_T_object,
                                rotation.tolist(), translation.tolist(), located.markers, list(located.boards),
                                list(located.reasons), state.smoothed, state.capture_stamp)
        self._object_publishers[name].put(message.to_json())

    def _publish_offsets(self, stamp: float, calibration: Calibration) -> None:
        message = OffsetsMessage(self.robot.name, stamp, self._offsets_seq, calibration.offsets,
                                 calibration.offset_sigmas, calibration.frames, calibration.observed_joints,
                                 calibration.play, calibration.play_sigmas)
        self._offsets_seq += 1
        payload = message.to_json()
        self._offsets_publisher.put(payload)
        self._latest_offsets = payload
        log.info("offsets now %s (deg)", ", ".join(f"{n} {np.degrees(v):+.2f}±{np.degrees(calibration.offset_sigmas[n]):.2f}"
                                                   for n, v in calibration.offsets.items()))

    def _log_progress(self) -> None:
        delivery = self._encoders.recent_delivery_ms()
        log.info("%d frames: %s; encoder delivery median %s", self._seq, self._window.summary(),
                 f"{statistics.median(delivery):.2f} ms" if delivery else "n/a")

    # -------------------------------------------------------------- queries (Zenoh's threads)

    def _answer_latest_state(self, query: zenoh.Query) -> None:
        self._reply(query, protocol.latest_state_key(self.robot.name), self._latest_state, StateMessage,
                    "no frame estimated yet")

    def _answer_calibrate(self, query: zenoh.Query) -> None:
        self._reply(query, protocol.calibrate_key(self.robot.name), self._latest_offsets, OffsetsMessage,
                    "no encoder offsets estimated yet: publish encoder readings and show the camera the arm")

    def _reply(self, query: zenoh.Query, key: str, payload: str | None, kind: type, missing: str) -> None:
        if payload is None:
            query.reply_err(ErrorMessage(self.robot.name, missing).to_json(), encoding=protocol.encoding(ErrorMessage))
        else:
            query.reply(key, payload, encoding=protocol.encoding(kind))

    # -------------------------------------------------------------- lifetime

    def close(self) -> None:
        self._declared.close()
        log.info("estimator for %s stopped after %d frames", self.robot.name, self._seq)

    def __enter__(self) -> "EstimatorService":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@contextlib.contextmanager
def _undeclaring(entity):
    try:
        yield entity
    finally:
        entity.undeclare()


class _Window:
    """Per-frame numbers since the last progress log."""

    def __init__(self):
        self._reset()

    def _reset(self) -> None:
        self._start = time.perf_counter()
        self._published_ms: list[float] = []
        self._estimate_ms: list[float] = []
        self._statuses: Counter[str] = Counter()
        self._with_encoders = 0

    def add(self, published_ms: float, estimate_ms: float, status: str, with_encoders: bool) -> None:
        self._published_ms.append(published_ms)
        self._estimate_ms.append(estimate_ms)
        self._statuses[status] += 1
        self._with_encoders += with_encoders

    def summary(self) -> str:
        """One line about the frames since the last summary; starts a new window."""
        frames = len(self._published_ms)
        rate = frames / max(time.perf_counter() - self._start, 1e-9)
        text = (f"{rate:.1f} frames/s, image to state published median {statistics.median(self._published_ms):.1f} ms "
                f"(max {max(self._published_ms):.1f}), estimate median {statistics.median(self._estimate_ms):.1f} ms, "
                f"{100 * self._with_encoders // frames}% with encoders, "
                + ", ".join(f"{status} {count}" for status, count in sorted(self._statuses.items())))
        self._reset()
        return text

"""`fidex move` over Zenoh: the control loop of fidex.service.control driving a running actuator and
reading a running estimator.

The plant streams a setpoint on `fidex/<robot>/command`, ramped toward each commanded goal, and
counts the arm at rest once the encoder readings on `fidex/<robot>/encoders` stop moving; an
"image" is the moment the arm came to rest, and its estimate is the first state on
`fidex/<robot>/state` stamped after it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Mapping

import numpy as np
import zenoh

from fidex_graph.solve.estimator import FrameEstimate
from fidex.service import protocol
from fidex.service.protocol import (CommandMessage, EncoderMessage, ErrorMessage, ObjectMessage, OffsetsMessage,
                                    ProtocolError, StateMessage)

log = logging.getLogger(__name__)


class MoveError(RuntimeError):
    """The services did not answer as the loop needs."""


def ramp_toward(setpoint: Mapping[str, float], goal: Mapping[str, float], max_step: float) -> dict[str, float]:
    """One tick of the ramp: each joint of `goal` (rad) moved from its `setpoint` (rad) toward its goal
    by at most `max_step` (rad), landing on the goal exactly once within reach. Every joint of `goal`
    must have a setpoint; joints of `setpoint` without a goal keep theirs."""
    if not max_step > 0:
        raise ValueError(f"max_step {max_step!r} must be > 0 rad")
    stepped = dict(setpoint)
    for name, target in goal.items():
        here = setpoint[name]
        stepped[name] = float(min(max(target, here - max_step), here + max_step))
    return stepped


# At rest means no reading moved more than this: two STS3215 ticks (2 pi / 4096 = 1.53 mrad each),
# so a reading flickering between two ticks still counts as still.
REST_TOLERANCE_RAD = 3e-3
# At 20 Hz the actuator lets each command move a target min(0.15 rad, 1.5 rad/s * 0.05 s) = 0.075 rad
# from the reading, well above the ~0.04 rad a loaded servo rests short of its goal; at 50 Hz that
# bound would be 0.03 rad, under a loaded joint's error, and that joint would stop short.
STREAM_RATE_HZ = 20.0
RAMP_SPEED_RAD_S = 0.5  # far under the actuator's 1.5 rad/s, so the servos keep up with the ramp


class ZenohArm:
    """A control.Plant: a setpoint streamed out at `rate_hz`, encoder readings in.

    The actuator moves each target at most one step from its present reading and holds once
    commands stop for half a second, so one message cannot carry the arm far or keep it there.
    A daemon thread therefore sends the setpoint every tick, ramped toward the goal at
    `speed_rad_s`, and keeps sending the goal once there, until close().
    """

    def __init__(self, session: zenoh.Session, robot: str, *, rest_tolerance_rad: float = REST_TOLERANCE_RAD,
                 rest_window_s: float = 0.3, timeout_s: float = 5.0, rate_hz: float = STREAM_RATE_HZ,
                 speed_rad_s: float = RAMP_SPEED_RAD_S):
        for label, value in (("rate_hz", rate_hz), ("speed_rad_s", speed_rad_s)):
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{label} {value!r} must be finite and > 0")
        self._session, self._robot = session, robot
        self._rest_tolerance, self._rest_window, self._timeout = rest_tolerance_rad, rest_window_s, timeout_s
        self._period, self._speed = 1.0 / rate_hz, speed_rad_s
        # One condition guards the readings, the goal and the setpoint; it is notified when any changes.
        self._state = threading.Condition()
        self._readings: list[tuple[float, dict[str, float]]] = []  # (arrival, positions), recent first
        self._goal: dict[str, float] = {}  # rad, command frame: where each commanded joint is going
        self._setpoint: dict[str, float] = {}  # rad, command frame: what the stream sends now
        self._seq = 0
        self._sent: list[float] = []  # monotonic times of the latest commands put, recent first
        self._stop = threading.Event()
        self._publisher = session.declare_publisher(protocol.command_key(robot), encoding=protocol.encoding(
            CommandMessage))
        self._subscriber = session.declare_subscriber(protocol.encoders_key(robot), self._on_encoders)
        self._thread = threading.Thread(target=self._stream, name=f"ZenohArm {robot}", daemon=True)
        self._thread.start()

    def _on_encoders(self, sample: zenoh.Sample) -> None:
        try:
            message = EncoderMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            drop_once(protocol.encoders_key(self._robot), err)
            return
        with self._state:
            self._readings.insert(0, (time.monotonic(), message.positions))
            del self._readings[200:]
            self._state.notify_all()

    def _stream(self) -> None:
        failing = False
        next_tick = time.monotonic()
        while not self._stop.wait(max(0.0, next_tick - time.monotonic())):
            # A full period after this tick, never sooner, even after a stall: the actuator bounds each
            # command by the time since the previous one, so a quick second command would be clamped
            # back toward the reading.
            next_tick = time.monotonic() + self._period
            try:
                with self._state:
                    if not self._goal:
                        continue
                    self._setpoint = ramp_toward(self._setpoint, self._goal, self._speed * self._period)
                    message = CommandMessage(self._robot, time.time(), self._seq, dict(self._setpoint))
                    self._seq += 1
                    self._state.notify_all()
                self._publisher.put(message.to_json())
                with self._state:
                    self._sent.insert(0, time.monotonic())
                    del self._sent[200:]
            except Exception:  # the stream is the arm's keep-alive: log and go on, once per outage
                if not failing:
                    log.exception("could not send a command on %s; retrying every tick",
                                  protocol.command_key(self._robot))
                failing = True
            else:
                if failing:
                    log.info("sending commands on %s again", protocol.command_key(self._robot))
                failing = False

    def _no_readings(self) -> MoveError:
        return MoveError(f"no encoder readings on {protocol.encoders_key(self._robot)} "
                         "(is `fidex actuate` running?)")

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        """Set the goal (rad, command frame) of the named joints; the others keep theirs. A joint's
        ramp starts from its latest reading. Waits up to timeout_s for a first reading."""
        goal = {name: float(value) for name, value in targets.items()}
        if not all(math.isfinite(value) for value in goal.values()):
            raise ValueError(f"targets must be finite numbers of rad: {targets}")
        if self._stop.is_set():
            raise RuntimeError("this ZenohArm is closed")
        with self._state:
            reading = self._latest_reading()
            unread = sorted(set(goal) - set(self._setpoint) - set(reading))
            if unread:
                raise MoveError(f"no reading of {', '.join(unread)} on {protocol.encoders_key(self._robot)}")
            for name in goal:
                self._setpoint.setdefault(name, reading[name])
            self._goal.update(goal)
        return goal

    def reading(self) -> dict[str, float]:
        """The latest encoder reading (rad, command frame); waits up to timeout_s for a first one."""
        with self._state:
            return dict(self._latest_reading())

    def _latest_reading(self) -> dict[str, float]:
        """Lock held."""
        if not self._state.wait_for(lambda: self._readings, self._timeout):
            raise self._no_readings()
        return self._readings[0][1]

    def _ramped(self) -> bool:
        """The setpoint is at the goal (exactly: ramp_toward lands on it); lock held."""
        return all(self._setpoint[name] == goal for name, goal in self._goal.items())

    def settle(self) -> bool:
        """Wait until the ramp has reached the goal, then until no reading moved more than the
        tolerance over a window in which the goal went out at least twice; False when that takes
        more than timeout_s after the ramp. (Readings alone stand still whenever no command reaches
        the actuator, as on a loaded machine: still readings without commands are no rest.)"""
        with self._state:
            # The ramp takes (farthest joint) / speed; twice that plus the timeout covers a slow thread.
            farthest_rad = max((abs(goal - self._setpoint[name]) for name, goal in self._goal.items()), default=0.0)
            ramped = self._state.wait_for(lambda: self._stop.is_set() or self._ramped(),
                                          2 * farthest_rad / self._speed + self._timeout)
            if not ramped or self._stop.is_set():
                return False
        start = time.monotonic()
        time.sleep(self._rest_window)  # let the last step reach the servos first
        while time.monotonic() - start < self._timeout:
            with self._state:
                since = time.monotonic() - self._rest_window
                recent = [positions for arrival, positions in self._readings if arrival > since]
                commanded = sum(sent > since for sent in self._sent)
            if commanded >= 2 and len(recent) >= 2 and all(abs(a[name] - recent[0][name]) <= self._rest_tolerance
                                                           for a in recent for name in recent[0]):
                return True
            time.sleep(0.02)
        if not self._readings:
            raise self._no_readings()
        return False

    def close(self) -> None:
        """Stop the stream (the actuator holds once its watchdog sees it stopped) and undeclare."""
        if self._stop.is_set():
            return
        self._stop.set()
        with self._state:
            self._state.notify_all()  # wake a settle waiting on the ramp
        self._thread.join()
        self._subscriber.undeclare()
        self._publisher.undeclare()


class StateWatch:
    """The estimator's states, for `capture` (a moment) and `estimate` (the first state after it)."""

    def __init__(self, session: zenoh.Session, robot: str, timeout_s: float = 5.0):
        self._robot, self._timeout = robot, timeout_s
        self._latest: StateMessage | None = None
        self._arrived = threading.Condition()
        self._subscriber = session.declare_subscriber(protocol.state_key(robot), self._on_state)

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            state = StateMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            drop_once(protocol.state_key(self._robot), err)
            return
        with self._arrived:
            self._latest = state
            self._arrived.notify_all()

    @staticmethod
    def capture() -> float:
        return time.time()

    def estimate(self, after: float) -> FrameEstimate:
        with self._arrived:
            # A frame the estimator took after `after` may have been captured before it, while the arm moved.
            if not self._arrived.wait_for(lambda: self._latest is not None and _captured(self._latest) > after,
                                          self._timeout):
                raise MoveError(f"no state on {protocol.state_key(self._robot)} within {self._timeout:g} s "
                                "(is `fidex serve` running?)")
            state = self._latest
        return FrameEstimate(state.status, list(state.reasons), joints=dict(state.joints),
                             joint_sigmas=dict(state.joint_sigmas), unobserved_joints=list(state.unobserved_joints))

    def close(self) -> None:
        self._subscriber.undeclare()


class FrameWatch:
    """The camera's frames on `fidex/<robot>/camera/image`, for `after` (frames captured after a moment)."""

    def __init__(self, session: zenoh.Session, robot: str, timeout_s: float = 5.0):
        self._robot, self._timeout = robot, timeout_s
        self._latest: tuple[float, np.ndarray] | None = None  # (capture stamp, BGR)
        self._arrived = threading.Condition()
        self._subscriber = session.declare_subscriber(protocol.camera_image_key(robot), self._on_frame)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            header, image = protocol.received_frame(sample)
        except ProtocolError as err:
            drop_once(protocol.camera_image_key(self._robot), err)
            return
        with self._arrived:
            self._latest = (header.stamp, image)
            self._arrived.notify_all()

    def after(self, stamp: float, count: int = 1) -> list[tuple[np.ndarray, float]]:
        """`count` successive frames (BGR, capture stamp) captured after `stamp` (UNIX s)."""
        frames: list[tuple[np.ndarray, float]] = []
        with self._arrived:
            while len(frames) < count:
                newer = frames[-1][1] if frames else stamp
                if not self._arrived.wait_for(lambda: self._latest is not None and self._latest[0] > newer,
                                              self._timeout):
                    raise MoveError(f"no camera frame on {protocol.camera_image_key(self._robot)} within "
                                    f"{self._timeout:g} s (is `fidex sim` or a Zenoh camera running?)")
                frames.append((self._latest[1], self._latest[0]))
        return frames

    def close(self) -> None:
        self._subscriber.undeclare()


def _captured(state: StateMessage) -> float:
    """When the state's image was captured (UNIX s), as near as the estimator says."""
    return state.stamp if state.capture_stamp is None else state.capture_stamp


_dropped: set[str] = set()


def drop_once(key: str, err: ProtocolError) -> None:
    """Log a malformed sample on `key` once per key (a sender that is wrong once is wrong at 50 Hz)."""
    if key not in _dropped:
        _dropped.add(key)
        log.warning("ignoring malformed samples on %s (%s)", key, err)


def estimator_calibration(session: zenoh.Session, robot: str, timeout_s: float = 5.0) -> OffsetsMessage:
    """The running estimator's encoder offsets (rad) and what they rest on, from its `calibrate` queryable."""
    key = protocol.calibrate_key(robot)
    replies = list(session.get(key, timeout=timeout_s))
    if not replies:
        raise MoveError(f"no estimator answered on {key} within {timeout_s:g} s (is `fidex serve` running?)")
    try:
        if replies[0].ok is None:
            raise MoveError(f"the estimator says: {ErrorMessage.from_json(replies[0].err.payload.to_bytes()).error}")
        return OffsetsMessage.from_json(replies[0].ok.payload.to_bytes())
    except ProtocolError as err:
        raise MoveError(f"malformed reply on {key}: {err}") from None


def wait_for_object(session: zenoh.Session, robot: str, name: str, timeout_s: float = 5.0,
                    settled_m: float | None = None) -> ObjectMessage | None:
    """The first pose of object `name` the estimator publishes after this call whose every translation
    sigma is within `settled_m` (None: any pose), waiting up to timeout_s; then the most certain pose
    that came, or None when none came (the object is not in view, or the estimator was not started
    with it)."""
    key = protocol.object_key(robot, name)
    arrived: list[ObjectMessage] = []
    done = threading.Condition()

    def uncertainty(message: ObjectMessage) -> float:
        return max(message.translation_sigmas)

    def settled() -> bool:
        return bool(arrived) and (settled_m is None or uncertainty(arrived[-1]) <= settled_m)

    def on_object(sample: zenoh.Sample) -> None:
        try:
            message = ObjectMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            drop_once(key, err)
            return
        with done:
            arrived.append(message)
            done.notify_all()

    subscriber = session.declare_subscriber(key, on_object)
    try:
        with done:
            if done.wait_for(settled, timeout_s):
                return arrived[-1]
            return min(arrived, key=uncertainty) if arrived else None
    finally:
        subscriber.undeclare()


def latest_state(session: zenoh.Session, robot: str, timeout_s: float = 5.0) -> StateMessage:
    """The running estimator's latest state, from its `state/latest` queryable."""
    key = protocol.latest_state_key(robot)
    replies = [reply.ok for reply in session.get(key, timeout=timeout_s) if reply.ok is not None]
    if not replies:
        raise MoveError(f"no state on {key} within {timeout_s:g} s (is `fidex serve` running?)")
    try:
        return StateMessage.from_json(replies[0].payload.to_bytes())
    except ProtocolError as err:
        raise MoveError(f"malformed reply on {key}: {err}") from None

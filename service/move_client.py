"""`fidex move` over Zenoh: the control loop of service.control driving a running actuator and
reading a running estimator.

The plant publishes commands on `fidex/<robot>/command` and counts the arm at rest once the
encoder readings on `fidex/<robot>/encoders` stop moving; an "image" is the moment the arm
came to rest, and its estimate is the first state on `fidex/<robot>/state` stamped after it.
"""

from __future__ import annotations

import threading
import time

import zenoh

from fidex_graph.estimator import FrameEstimate
from service import protocol
from service.protocol import CommandMessage, EncoderMessage, ErrorMessage, OffsetsMessage, StateMessage


class MoveError(RuntimeError):
    """The services did not answer as the loop needs."""


class ZenohArm:
    """A control.Plant: commands out, encoder readings in."""

    def __init__(self, session: zenoh.Session, robot: str, *, rest_tolerance_rad: float = 1e-3,
                 rest_window_s: float = 0.3, timeout_s: float = 5.0):
        self._session, self._robot = session, robot
        self._rest_tolerance, self._rest_window, self._timeout = rest_tolerance_rad, rest_window_s, timeout_s
        self._readings: list[tuple[float, dict[str, float]]] = []  # (arrival, positions), recent first
        self._lock = threading.Lock()
        self._seq = 0
        self._publisher = session.declare_publisher(protocol.command_key(robot), encoding=protocol.encoding(
            CommandMessage))
        self._subscriber = session.declare_subscriber(protocol.encoders_key(robot), self._on_encoders)

    def _on_encoders(self, sample: zenoh.Sample) -> None:
        message = EncoderMessage.from_json(sample.payload.to_bytes())
        with self._lock:
            self._readings.insert(0, (time.monotonic(), message.positions))
            del self._readings[200:]

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        self._publisher.put(CommandMessage(self._robot, time.time(), self._seq, dict(targets)).to_json())
        self._seq += 1
        return dict(targets)

    def settle(self) -> bool:
        """Wait until no reading moved more than the tolerance over the window; False on timeout."""
        start = time.monotonic()
        time.sleep(self._rest_window)  # let the command reach the servos first
        while time.monotonic() - start < self._timeout:
            with self._lock:
                recent = [positions for arrival, positions in self._readings
                          if arrival > time.monotonic() - self._rest_window]
            if len(recent) >= 2 and all(abs(a[name] - recent[0][name]) <= self._rest_tolerance
                                        for a in recent for name in recent[0]):
                return True
            time.sleep(0.02)
        if not self._readings:
            raise MoveError(f"no encoder readings on {protocol.encoders_key(self._robot)} (is `fidex actuate` running?)")
        return False

    def close(self) -> None:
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
        with self._arrived:
            self._latest = StateMessage.from_json(sample.payload.to_bytes())
            self._arrived.notify_all()

    @staticmethod
    def capture() -> float:
        return time.time()

    def estimate(self, after: float) -> FrameEstimate:
        with self._arrived:
            if not self._arrived.wait_for(lambda: self._latest is not None and self._latest.stamp > after,
                                          self._timeout):
                raise MoveError(f"no state on {protocol.state_key(self._robot)} within {self._timeout:g} s "
                                "(is `fidex serve` running?)")
            state = self._latest
        return FrameEstimate(state.status, list(state.reasons), joints=dict(state.joints),
                             joint_sigmas=dict(state.joint_sigmas), unobserved_joints=list(state.unobserved_joints))

    def close(self) -> None:
        self._subscriber.undeclare()


def estimator_offsets(session: zenoh.Session, robot: str, timeout_s: float = 5.0) -> dict[str, float]:
    """The running estimator's encoder offsets (rad), from its `calibrate` queryable."""
    replies = list(session.get(protocol.calibrate_key(robot), timeout=timeout_s))
    if not replies:
        raise MoveError(f"no estimator answered on {protocol.calibrate_key(robot)} (is `fidex serve` running?)")
    if replies[0].ok is None:
        raise MoveError(f"the estimator says: {ErrorMessage.from_json(replies[0].err.payload.to_bytes()).error}")
    return OffsetsMessage.from_json(replies[0].ok.payload.to_bytes()).offsets

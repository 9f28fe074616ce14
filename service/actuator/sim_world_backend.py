"""SimWorldArm: the servos of a running `fidex sim` world (fidex.service.sim_world_service), over Zenoh.

The world's bus: readings arrive on `fidex/<robot>/sim/servos` at its physics rate and `send`
puts the goals on `fidex/<robot>/sim/goal`, both in the servos' calibrated frame as a SimArm's.
The world advances its own physics; this device only carries messages.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Mapping

import zenoh

from fidex.service import protocol
from fidex.service.actuator.device import ArmDevice, DeviceError, checked_targets
from fidex.service.protocol import CommandMessage, EncoderMessage, ProtocolError


class SimWorldArm(ArmDevice):
    STALE_AFTER_S = 0.5  # a reading older than this means the world has stopped

    def __init__(self, session: zenoh.Session, robot: str, joint_names: tuple[str, ...],
                 connect_timeout_s: float = 10.0):
        self.joint_names = joint_names
        self._session, self._robot, self._timeout = session, robot, connect_timeout_s
        self._arrived = threading.Condition()
        self._latest: tuple[float, dict[str, float]] | None = None  # (arrival, monotonic s; positions)
        self._seq = 0
        self._subscriber = None
        self._publisher = None

    def connect(self) -> None:
        """Wait (up to the timeout) for the world's first reading."""
        self._publisher = self._session.declare_publisher(protocol.sim_goal_key(self._robot),
                                                          encoding=protocol.encoding(CommandMessage))
        self._subscriber = self._session.declare_subscriber(protocol.sim_servos_key(self._robot), self._on_servos)
        with self._arrived:
            if not self._arrived.wait_for(lambda: self._latest is not None, self._timeout):
                self.disconnect()
                raise DeviceError(f"no simulated world on {protocol.sim_servos_key(self._robot)} within "
                                  f"{self._timeout:g} s (is `fidex sim` running?)")

    def _on_servos(self, sample: zenoh.Sample) -> None:
        try:
            message = EncoderMessage.from_json(sample.payload.to_bytes())
        except ProtocolError:
            return
        if set(message.positions) != set(self.joint_names):
            return
        with self._arrived:
            self._latest = (time.monotonic(), message.positions)
            self._arrived.notify_all()

    def read(self) -> dict[str, float]:
        self._check_connected()
        with self._arrived:
            arrival, positions = self._latest
        if time.monotonic() - arrival > self.STALE_AFTER_S:
            raise DeviceError(f"the simulated world's servos went quiet ({protocol.sim_servos_key(self._robot)})")
        return dict(positions)

    def send(self, targets: Mapping[str, float]) -> dict[str, float]:
        self._check_connected()
        goal = checked_targets(targets, self.joint_names)
        self._publisher.put(CommandMessage(self._robot, time.time(), self._seq, goal).to_json())
        self._seq += 1
        return goal

    def disconnect(self) -> None:
        for entity in (self._subscriber, self._publisher):
            if entity is not None:
                entity.undeclare()
        self._subscriber = self._publisher = None

    def _check_connected(self) -> None:
        if self._subscriber is None or self._latest is None:
            raise DeviceError("the simulated world's arm is not connected: call connect() first")

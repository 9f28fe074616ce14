"""SimArm: the simulated SO-100 (fidex.service.sim.SimWorld) behind the device interface.

Thin on purpose: the world already speaks the calibrated frame (its readings are
quantise(motor) - true offset, its commands drive the motor to target + true offset). The caller
owns the world and its clock: after `send`, step or settle the world for the arm to move.
"""

from __future__ import annotations

from collections.abc import Mapping

from fidex.service.actuator.device import ArmDevice, DeviceError, checked_targets
from fidex.service.sim.world import SimWorld


class SimArm(ArmDevice):
    def __init__(self, world: SimWorld):
        self.world = world
        self.joint_names = world.robot.model.joint_names
        self._connected = False

    def connect(self) -> None:
        self._connected = True

    def read(self) -> dict[str, float]:
        self._check_connected()
        return self.world.encoder_readings()

    def send(self, targets: Mapping[str, float]) -> dict[str, float]:
        self._check_connected()
        return self.world.command(checked_targets(targets, self.joint_names))

    def disconnect(self) -> None:
        """Leaves the world (owned by the caller) open and its servos holding their goals."""
        self._connected = False

    def _check_connected(self) -> None:
        if not self._connected:
            raise DeviceError("the simulated arm is not connected: call connect() first")

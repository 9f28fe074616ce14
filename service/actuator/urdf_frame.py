"""A LeRobot-driven arm seen in the URDF's frame, through the robot's fixed `[lerobot]` map.

`FeetechArm` and `LeRobotArm` read and drive in LeRobot's frame: its degrees-mode angle in
radians, zero at the middle of the recorded range, turning the way the servo counts. Everything
above the device speaks the URDF's calibrated frame (fidex.service.actuator.device): the safety
envelope's URDF limits, the estimator's encoder factors and `fidex calibrate --write`, whose
offsets are against readings through the map. robot.toml's `[lerobot]` gives, per joint,
urdf = sign * lerobot + zero_rad; `InUrdfFrame` applies it to every reading and its inverse to
every target, so each backend reads an arm alike.
"""

from __future__ import annotations

from collections.abc import Mapping

from fidex_graph.model.robot_facts import LeRobotJoint
from fidex.service.actuator.device import ArmDevice, checked_targets


class InUrdfFrame(ArmDevice):
    """`device` (angles in LeRobot's frame) with readings and targets in the URDF's."""

    def __init__(self, device: ArmDevice, lerobot_map: Mapping[str, LeRobotJoint]):
        missing = [name for name in device.joint_names if name not in lerobot_map]
        if missing:
            raise ValueError(f"the [lerobot] map has no entry for {', '.join(missing)}")
        self.device = device
        self.joint_names = device.joint_names
        self._map = dict(lerobot_map)

    def connect(self) -> None:
        self.device.connect()

    def read(self) -> dict[str, float]:
        return self._to_urdf(self.device.read())

    def send(self, targets: Mapping[str, float]) -> dict[str, float]:
        targets = checked_targets(targets, self.joint_names)
        return self._to_urdf(self.device.send({name: self._map[name].lerobot_rad(angle)
                                               for name, angle in targets.items()}))

    def disconnect(self) -> None:
        self.device.disconnect()

    def _to_urdf(self, lerobot_angles: Mapping[str, float]) -> dict[str, float]:
        return {name: self._map[name].urdf_rad(angle) for name, angle in lerobot_angles.items()}

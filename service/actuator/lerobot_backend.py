"""LeRobotArm: the SO-100 through LeRobot's own driver, `lerobot.robots.so_follower.SOFollower`.

lerobot is optional and heavy (FACTS.md "LeRobot"): it is imported only when `so_follower_arm`
builds a robot, and a missing install is one clear error.

Units at this edge: with `use_degrees=True` SOFollower reports and takes the arm joints in LeRobot
degrees, (present - mid) * 360 / 4095, which are fidex's readings in degrees; the gripper it always
keeps in percent of its recorded range (0..100, clamped, reversed when drive_mode is 1), which is
turned back into ticks and then radians here. LeRobot truncates targets to whole ticks below what
it returns (at most one tick, 0.09 deg).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path

from fidex.service.actuator.device import ArmDevice, DeviceError, checked_targets
from fidex.service.actuator.lerobot_calibration import (
    Calibration, MotorCalibration, check_motor_map, rad_to_present, ticks_to_rad)

DEGREES = "degrees"  # LeRobot MotorNormMode values
PERCENT = "range_0_100"


class LeRobotUnavailableError(DeviceError):
    """lerobot (or its SOFollower) cannot be imported."""


def so_follower_arm(port: str, robot_id: str, motor_ids: Mapping[str, int],
                    calibration_dir: Path | None = None) -> "LeRobotArm":
    """An SO-100 or SO-101 on `port` driven by LeRobot with its calibration `robot_id` (LeRobot's
    --robot.id), its motors at `motor_ids` (robot.toml's); `calibration_dir` defaults to LeRobot's own
    (<root>/robots/so_follower)."""
    try:
        from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig
    except ImportError as error:
        raise LeRobotUnavailableError(f"the lerobot backend needs LeRobot with lerobot.robots.so_follower: "
                                      f"pip install lerobot (import failed: {error})") from None
    config = SOFollowerRobotConfig(port=port, id=robot_id, calibration_dir=calibration_dir, use_degrees=True)
    return LeRobotArm(SOFollower(config), motor_ids)


def lerobot_to_rad(value: float, mode: str, motor: MotorCalibration) -> float:
    """A LeRobot position (degrees, or percent of the range for PERCENT) as a reading (rad)."""
    if mode == DEGREES:
        return math.radians(value)
    if mode == PERCENT:
        percent = 100 - value if motor.drive_mode else value
        return ticks_to_rad(motor.range_min + percent / 100 * (motor.range_max - motor.range_min), motor)
    raise DeviceError(f"LeRobot position mode {mode!r} is not supported (only {DEGREES}, {PERCENT})")


def rad_to_lerobot(angle_rad: float, mode: str, motor: MotorCalibration) -> float:
    """A target (rad, clamped to the calibrated range) as LeRobot's position (degrees, or percent)."""
    angle = min(max(angle_rad, ticks_to_rad(motor.range_min, motor)), ticks_to_rad(motor.range_max, motor))
    if mode == DEGREES:
        return math.degrees(angle)
    if mode == PERCENT:
        percent = (rad_to_present(angle, motor) - motor.range_min) / (motor.range_max - motor.range_min) * 100
        return 100 - percent if motor.drive_mode else percent
    raise DeviceError(f"LeRobot position mode {mode!r} is not supported (only {DEGREES}, {PERCENT})")


class LeRobotArm(ArmDevice):
    """Wraps a not-yet-connected SOFollower (or anything with its connect / is_calibrated /
    calibration / bus.motors / get_observation / send_action / disconnect)."""

    def __init__(self, robot, motor_ids: Mapping[str, int]):
        self.robot = robot
        self.motor_ids = dict(motor_ids)  # joint name -> bus id the calibration must give
        self.joint_names = tuple(robot.bus.motors)
        self._calibration: Calibration | None = None

    def connect(self) -> None:
        if self._calibration is not None:
            raise DeviceError("the LeRobot arm is already connected")
        self.robot.connect(calibrate=False)  # LeRobot's calibration is interactive (input()); not here
        try:
            if not self.robot.is_calibrated:
                raise DeviceError(f"LeRobot finds no calibration, or another one in the servos, for robot id "
                                  f"{getattr(self.robot, 'id', '?')!r}: run lerobot-calibrate first")
            calibration = {name: MotorCalibration(c.id, c.drive_mode, c.homing_offset, c.range_min, c.range_max)
                           for name, c in self.robot.calibration.items()}
            check_motor_map(calibration, self.motor_ids, source="LeRobot's calibration")
        except BaseException:
            self.robot.disconnect()
            raise
        self._calibration = calibration

    def read(self) -> dict[str, float]:
        calibration = self._connected()
        observation = self.robot.get_observation()
        return {name: lerobot_to_rad(observation[f"{name}.pos"], self._mode(name), calibration[name])
                for name in self.joint_names}

    def send(self, targets: Mapping[str, float]) -> dict[str, float]:
        calibration = self._connected()
        targets = checked_targets(targets, self.joint_names)
        action = {f"{name}.pos": rad_to_lerobot(angle, self._mode(name), calibration[name])
                  for name, angle in targets.items()}
        sent = self.robot.send_action(action)
        return {name: lerobot_to_rad(sent[f"{name}.pos"], self._mode(name), calibration[name]) for name in targets}

    def disconnect(self) -> None:
        if self._calibration is not None:
            self._calibration = None
            self.robot.disconnect()

    def _connected(self) -> Calibration:
        if self._calibration is None:
            raise DeviceError("the LeRobot arm is not connected: call connect() first")
        return self._calibration

    def _mode(self, name: str) -> str:
        mode = self.robot.bus.motors[name].norm_mode
        return getattr(mode, "value", mode)

"""LeRobotArm without LeRobot: the missing-package error, and its unit conversions against a fake robot.

The fake has only what LeRobotArm touches on an SOFollower, and converts as FACTS.md says LeRobot
does: degrees = (present - mid) * 360 / 4095 for the arm, percent of the range for the gripper.
"""

import math
import sys
from types import SimpleNamespace

import pytest

from fidex.service.actuator.device import DeviceError
from fidex.service.actuator.lerobot_backend import (LeRobotArm, LeRobotUnavailableError, lerobot_to_rad, rad_to_lerobot,
                                              so_follower_arm)
from fidex.service.actuator.lerobot_calibration import MotorCalibration
from fidex_graph.model.robots import load_robot

SO100_MOTOR_IDS = load_robot("so100").facts.motor_ids  # robot.toml's bus ids
RANGES = {"shoulder_pan": (758, 3292), "shoulder_lift": (822, 3140), "elbow_flex": (850, 3080),
          "wrist_flex": (870, 3210), "wrist_roll": (0, 4095), "gripper": (2025, 3495)}


class FakeFollower:
    """Present positions in ticks behind SOFollower's observation/action dicts."""

    def __init__(self, gripper_drive_mode=0, calibrated=True):
        self.calibration = {
            name: SimpleNamespace(id=SO100_MOTOR_IDS[name], drive_mode=gripper_drive_mode * (name == "gripper"),
                                  homing_offset=0, range_min=low, range_max=high)
            for name, (low, high) in RANGES.items()}
        modes = {name: "range_0_100" if name == "gripper" else "degrees" for name in RANGES}
        self.bus = SimpleNamespace(motors={name: SimpleNamespace(norm_mode=mode) for name, mode in modes.items()})
        self.present = {name: (low + high) // 2 + 100 for name, (low, high) in RANGES.items()}
        self.is_calibrated = calibrated
        self.connected = False

    def connect(self, calibrate=True):
        assert calibrate is False  # LeRobot's calibration prompts on stdin
        self.connected = True

    def disconnect(self):
        self.connected = False

    def _to_lerobot(self, name, ticks):
        c = self.calibration[name]
        if name == "gripper":
            percent = (min(max(ticks, c.range_min), c.range_max) - c.range_min) / (c.range_max - c.range_min) * 100
            return 100 - percent if c.drive_mode else percent
        return (ticks - (c.range_min + c.range_max) / 2) * 360 / 4095

    def get_observation(self):
        return {f"{name}.pos": self._to_lerobot(name, ticks) for name, ticks in self.present.items()}

    def send_action(self, action):
        self.last_action = dict(action)
        return dict(action)


def test_a_missing_lerobot_is_one_clear_line(monkeypatch):
    monkeypatch.setitem(sys.modules, "lerobot", None)  # makes `import lerobot...` fail, installed or not
    with pytest.raises(LeRobotUnavailableError, match="pip install lerobot") as raised:
        so_follower_arm("/dev/ttyACM0", "my_arm", SO100_MOTOR_IDS)
    assert "\n" not in str(raised.value)


@pytest.mark.parametrize("drive_mode", [0, 1])
def test_readings_are_the_ticks_in_radians(drive_mode):
    robot = FakeFollower(gripper_drive_mode=drive_mode)
    with LeRobotArm(robot, SO100_MOTOR_IDS) as arm:
        assert robot.connected and arm.joint_names == tuple(SO100_MOTOR_IDS)
        readings = arm.read()
        for name, (low, high) in RANGES.items():
            expected = (robot.present[name] - (low + high) / 2) * 2 * math.pi / 4095
            assert readings[name] == pytest.approx(expected, abs=1e-9)
    assert not robot.connected


@pytest.mark.parametrize("drive_mode", [0, 1])
def test_targets_become_lerobot_units_clamped_to_the_range(drive_mode):
    robot = FakeFollower(gripper_drive_mode=drive_mode)
    with LeRobotArm(robot, SO100_MOTOR_IDS) as arm:
        sent = arm.send({"elbow_flex": 0.5, "gripper": 0.2, "wrist_flex": -9.0})
        assert robot.last_action["elbow_flex.pos"] == pytest.approx(math.degrees(0.5))
        gripper_ticks = (2025 + 3495) / 2 + 0.2 * 4095 / (2 * math.pi)
        percent = (gripper_ticks - 2025) / (3495 - 2025) * 100
        assert robot.last_action["gripper.pos"] == pytest.approx(100 - percent if drive_mode else percent)
        low_rad = (870 - (870 + 3210) / 2) * 2 * math.pi / 4095
        assert robot.last_action["wrist_flex.pos"] == pytest.approx(math.degrees(low_rad))
        assert sent == pytest.approx({"elbow_flex": 0.5, "gripper": 0.2, "wrist_flex": low_rad})


def test_the_conversions_invert_each_other():
    motor = MotorCalibration(6, 1, 0, 2025, 3495)
    for mode in ("degrees", "range_0_100"):
        for angle in (-0.9, -0.1, 0.0, 0.4, 1.1):
            assert lerobot_to_rad(rad_to_lerobot(angle, mode, motor), mode, motor) == pytest.approx(angle)
    with pytest.raises(DeviceError, match="not supported"):
        lerobot_to_rad(0.0, "range_m100_100", motor)


def test_an_uncalibrated_arm_is_refused_and_released():
    robot = FakeFollower(calibrated=False)
    with pytest.raises(DeviceError, match="lerobot-calibrate"):
        LeRobotArm(robot, SO100_MOTOR_IDS).connect()
    assert not robot.connected
    with pytest.raises(DeviceError, match="not connected"):
        LeRobotArm(FakeFollower(), SO100_MOTOR_IDS).read()

"""Test fixture data: an SO-100's six STS3215 servos as LeRobot might have calibrated them, emulated.

Shared by the feetech and lerobot backends' tests, which drive the same bus. Expected values are
worked from the emulated registers with the servo's and LeRobot's published formulas, never with
the code under test: present = actual - homing_offset, reading = (present - mid) * 2 pi / 4095
with mid = (range_min + range_max) / 2.
"""

import math

from fidex.service.actuator.lerobot_calibration import MotorCalibration
from fidex_graph.model.robots import load_robot
from servo_bus_emulator import HOMING_OFFSET, MAX_LIMIT, MIN_LIMIT, EmulatedServo

SO100_MOTOR_IDS = load_robot("so100").facts.motor_ids  # robot.toml's bus ids

ENTRIES = {  # (homing_offset, range_min, range_max) per joint, as LeRobot might have recorded
    "shoulder_pan": (-1000, 758, 3292), "shoulder_lift": (1311, 822, 3140), "elbow_flex": (-1519, 850, 3080),
    "wrist_flex": (977, 870, 3210), "wrist_roll": (-1270, 0, 4095), "gripper": (1432, 2025, 3495)}
CALIBRATION = {name: MotorCalibration(SO100_MOTOR_IDS[name], 0, *entry) for name, entry in ENTRIES.items()}
ACTUAL = {1: 1100, 2: 3300, 3: 500, 4: 3000, 5: 1000, 6: 3700}  # raw encoder counts at the start
TICK_RAD = 2 * math.pi / 4095
# The emulator is a Python thread: on a loaded machine it may take longer than a servo to answer.
REPLY_TIMEOUT_MS = 1000.0


def expected_reading(present, name, entries=ENTRIES):
    """The reading (rad) at a present position (ticks) under `entries`' range for joint `name`."""
    _, low, high = entries[name]
    return (present - (low + high) / 2) * TICK_RAD


def calibrated_servo(name, entries=ENTRIES, **kwargs):
    """A servo holding its LeRobot calibration, powered on, as after `lerobot-calibrate` and a restart."""
    servo_id = SO100_MOTOR_IDS[name]
    servo = EmulatedServo(servo_id, actual=ACTUAL[servo_id], **kwargs)
    homing, low, high = entries[name]
    servo.set_register(HOMING_OFFSET, homing)
    servo.set_register(MIN_LIMIT, low)
    servo.set_register(MAX_LIMIT, high)
    servo.power_on()
    return servo

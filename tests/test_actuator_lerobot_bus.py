"""LeRobotArm through LeRobot's own SOFollower and FeetechMotorsBus, against the emulated STS3215 bus.

These need lerobot, so they carry the `lerobot` mark, which the default run deselects (pyproject's
addopts). `.ci/run` runs them with `pytest -m lerobot` in an environment of lerobot 0.4.4 and what
its modules import (docs/install.md). Expected values come from the emulated registers and the
formulas in tests/so100_bus.py, and from fidex's own FeetechArm on the same bus: both must read an
arm alike.
"""

import pytest

from fidex.service.actuator.device import DeviceError
from fidex.service.actuator.feetech import FeetechArm
from fidex.service.actuator.lerobot_backend import LeRobotArm, so_follower_arm
from fidex.service.actuator.lerobot_calibration import (MotorCalibration, apply_offsets, load_calibration,
                                                        save_calibration)
from servo_bus_emulator import ServoBusEmulator
from so100_bus import (CALIBRATION, ENTRIES, REPLY_TIMEOUT_MS, SO100_MOTOR_IDS, TICK_RAD, calibrated_servo,
                       expected_reading)

pytestmark = pytest.mark.lerobot
ROBOT_ID = "emulated_arm"
ARM_JOINTS = [name for name in SO100_MOTOR_IDS if name != "gripper"]


@pytest.fixture
def bus():
    with ServoBusEmulator([calibrated_servo(name) for name in ENTRIES]) as emulator:
        yield emulator


@pytest.fixture
def calibration_dir(tmp_path):
    save_calibration(CALIBRATION, tmp_path / f"{ROBOT_ID}.json")
    return tmp_path


def lerobot_arm(port, calibration_dir) -> LeRobotArm:
    return so_follower_arm(port, ROBOT_ID, SO100_MOTOR_IDS, calibration_dir)


def ticks_for(angle_rad, name, entries=ENTRIES):
    """The present position (ticks, fractional) whose reading is `angle_rad`."""
    _, low, high = entries[name]
    return (low + high) / 2 + angle_rad / TICK_RAD


def test_it_is_lerobots_own_driver(bus, calibration_dir):
    from lerobot.motors.feetech import FeetechMotorsBus
    from lerobot.robots.so_follower import SOFollower

    arm = lerobot_arm(bus.port, calibration_dir)
    assert type(arm.robot) is SOFollower and type(arm.robot.bus) is FeetechMotorsBus


def test_connect_holds_where_the_arm_is_and_disconnect_lets_go(bus, calibration_dir):
    before = {i: (servo.actual, servo.present) for i, servo in bus.servos.items()}
    with lerobot_arm(bus.port, calibration_dir) as arm:
        assert arm.joint_names == tuple(SO100_MOTOR_IDS)
        arm.read()
        for servo in bus.servos.values():  # torque on at the goal a powered-up servo holds: its position
            assert servo.torque and servo.goal == servo.present
        assert {i: (s.actual, s.present) for i, s in bus.servos.items()} == before
    assert not any(servo.torque for servo in bus.servos.values())


def test_lerobot_reports_degrees_and_the_gripper_in_percent(bus, calibration_dir):
    with lerobot_arm(bus.port, calibration_dir) as arm:
        observation = arm.robot.get_observation()
    for name, servo_id in SO100_MOTOR_IDS.items():
        present, (_, low, high) = bus.servos[servo_id].present, ENTRIES[name]
        if name == "gripper":
            assert observation["gripper.pos"] == pytest.approx((present - low) / (high - low) * 100, abs=1e-9)
        else:
            assert observation[f"{name}.pos"] == pytest.approx((present - (low + high) / 2) * 360 / 4095, abs=1e-9)


def test_readings_are_the_registers_through_the_calibration(bus, calibration_dir):
    with lerobot_arm(bus.port, calibration_dir) as arm:
        readings = arm.read()
    for name, servo_id in SO100_MOTOR_IDS.items():
        assert readings[name] == pytest.approx(expected_reading(bus.servos[servo_id].present, name), abs=1e-9)


def test_lerobot_and_fidex_drivers_read_the_same_arm_alike(bus, calibration_dir):
    with lerobot_arm(bus.port, calibration_dir) as arm:
        through_lerobot = arm.read()
    with FeetechArm(bus.port, CALIBRATION, SO100_MOTOR_IDS, reply_timeout_ms=REPLY_TIMEOUT_MS) as arm:
        through_fidex = arm.read()
    assert through_lerobot == pytest.approx(through_fidex, abs=1e-9)


def test_targets_land_in_goal_position_within_a_tick(bus, calibration_dir):
    targets = {"shoulder_pan": 0.5, "elbow_flex": -0.25, "wrist_roll": 1.3}
    with lerobot_arm(bus.port, calibration_dir) as arm:
        untouched = {i: bus.servos[i].goal for i in (2, 4, 6)}
        sent = arm.send(targets)
        readings = arm.read()
        for name, angle in targets.items():
            goal = bus.servos[SO100_MOTOR_IDS[name]].goal
            assert 0 <= ticks_for(angle, name) - goal < 1  # LeRobot truncates to the tick below
            assert sent[name] == pytest.approx(angle, abs=1e-9)  # what LeRobot says it sent, in our units
            assert readings[name] == pytest.approx(expected_reading(goal, name), abs=1e-9)
        assert {i: bus.servos[i].goal for i in untouched} == untouched


@pytest.mark.parametrize("drive_mode", [0, 1])
def test_the_gripper_goes_through_percent_either_way_round(bus, tmp_path, drive_mode):
    calibration = dict(CALIBRATION)
    calibration["gripper"] = MotorCalibration(6, drive_mode, *ENTRIES["gripper"])
    save_calibration(calibration, tmp_path / f"{ROBOT_ID}.json")
    with lerobot_arm(bus.port, tmp_path) as arm:
        sent = arm.send({"gripper": 0.2})
        reading = arm.read()["gripper"]
        assert arm.robot.bus.motors["gripper"].norm_mode.value == "range_0_100"
    goal = bus.servos[6].goal
    assert abs(ticks_for(0.2, "gripper") - goal) <= 1  # percent rounds through floats before LeRobot truncates
    assert sent["gripper"] == pytest.approx(0.2, abs=1e-9)
    assert reading == pytest.approx(expected_reading(goal, "gripper"), abs=1e-9)


def test_goals_beyond_the_range_stop_at_its_ends(bus, calibration_dir):
    with lerobot_arm(bus.port, calibration_dir) as arm:
        sent = arm.send({"shoulder_lift": 10.0, "wrist_flex": -10.0})
        arm.read()
    _, lift_low, lift_high = ENTRIES["shoulder_lift"]
    _, wrist_low, _ = ENTRIES["wrist_flex"]
    assert lift_high - 1 <= bus.servos[2].goal <= lift_high
    assert wrist_low - 1 <= bus.servos[4].goal <= wrist_low  # and the servo's own limit clamps it back up
    assert bus.servos[4].actual == (wrist_low + ENTRIES["wrist_flex"][0]) % 4096
    assert sent == {"shoulder_lift": pytest.approx(expected_reading(lift_high, "shoulder_lift")),
                    "wrist_flex": pytest.approx(expected_reading(wrist_low, "wrist_flex"))}


@pytest.mark.parametrize("file", ["another calibration", "none"])
def test_a_calibration_the_servos_do_not_hold_is_refused_and_the_port_released(bus, tmp_path, file):
    if file == "another calibration":
        save_calibration(apply_offsets(CALIBRATION, {"elbow_flex": 0.2}), tmp_path / f"{ROBOT_ID}.json")
    arm = lerobot_arm(bus.port, tmp_path)
    with pytest.raises(DeviceError, match="lerobot-calibrate"):
        arm.connect()
    assert not arm.robot.bus.is_connected


def test_the_file_fidex_calibrate_writes_is_lerobots_and_both_read_it_alike(bus, tmp_path):
    """What `fidex calibrate --write` does (apply_offsets, save_calibration), loaded by LeRobot."""
    from lerobot.motors import MotorCalibration as LeRobotCalibration

    path = tmp_path / f"{ROBOT_ID}.json"
    save_calibration(CALIBRATION, path)
    with lerobot_arm(bus.port, tmp_path) as arm:
        before = arm.read()
    offsets = {"shoulder_pan": 0.05, "elbow_flex": -0.031, "wrist_roll": 0.4, "gripper": 0.12}
    save_calibration(apply_offsets(load_calibration(path), offsets), path)

    written = load_calibration(path)
    robot = lerobot_arm(bus.port, tmp_path).robot  # LeRobot's loader reads the file when the robot is built
    assert set(robot.calibration) == set(written)
    for name, entry in written.items():
        assert isinstance(robot.calibration[name], LeRobotCalibration)
        assert vars(robot.calibration[name]) == vars(entry)

    with FeetechArm(bus.port, written, SO100_MOTOR_IDS, write_calibration=True,
                    reply_timeout_ms=REPLY_TIMEOUT_MS) as arm:
        through_fidex = arm.read()  # the servos now hold the new homing offsets
    with lerobot_arm(bus.port, tmp_path) as arm:  # LeRobot finds its file in the servos: calibrated
        through_lerobot = arm.read()
    assert through_lerobot == pytest.approx(through_fidex, abs=1e-9)
    for name, reading in before.items():  # new reading = old reading + offset, to half a tick
        assert abs(through_lerobot[name] - (reading + offsets.get(name, 0.0))) <= TICK_RAD / 2 + 1e-12, name

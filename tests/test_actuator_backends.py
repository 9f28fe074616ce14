"""open_device: the backend registry and its errors."""

import json

import pytest

import dataclasses
import math

from fidex.service.actuator import BACKENDS, BackendError, open_device
from fidex.service.actuator.feetech import FeetechArm
from fidex.service.actuator.lerobot_backend import LeRobotUnavailableError
from fidex.service.actuator.urdf_frame import InUrdfFrame
from fidex_graph.model.robots import load_robot
from servo_bus_emulator import ServoBusEmulator
from so100_bus import ACTUAL, ENTRIES, REPLY_TIMEOUT_MS, calibrated_servo, expected_reading

SO100_MOTOR_IDS = load_robot("so100").facts.motor_ids  # robot.toml's bus ids


def write_calibration(path):
    entry = {"drive_mode": 0, "homing_offset": 0, "range_min": 100, "range_max": 4000}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({name: {"id": i, **entry} for name, i in SO100_MOTOR_IDS.items()}))
    return path


def test_the_backends_are_listed_in_the_error(so100):
    assert set(BACKENDS) == {"feetech", "lerobot", "sim", "sim-world"}
    with pytest.raises(BackendError, match="unknown actuator backend 'dynamixel' .*feetech, lerobot, sim, sim-world"):
        open_device("dynamixel", so100)


def test_feetech_from_a_file_or_a_lerobot_id(so100, tmp_path, monkeypatch):
    arm = open_device("feetech", so100, port="/dev/ttyACM0", calibration=write_calibration(tmp_path / "a.json"))
    assert isinstance(arm, InUrdfFrame) and isinstance(arm.device, FeetechArm)
    assert arm.joint_names == so100.model.joint_names
    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path / "root"))
    write_calibration(tmp_path / "root" / "robots" / "so_follower" / "arm7.json")
    arm = open_device("feetech", so100, port="/dev/ttyACM0", robot_id="arm7")
    assert arm.device.calibration["gripper"].range_max == 4000


def test_feetech_reads_and_drives_in_the_urdf_frame_through_the_robots_lerobot_map(so100, tmp_path):
    # The emulated bus of test_actuator_feetech: LeRobot's angle of each joint is worked from its
    # registers there; the URDF's is sign * that + zero (robot.toml [lerobot]: shoulder_pan -1, 0;
    # shoulder_lift +1, -pi/2).
    path = tmp_path / "arm.json"
    path.write_text(json.dumps({name: {"id": SO100_MOTOR_IDS[name], "drive_mode": 0, "homing_offset": entry[0],
                                       "range_min": entry[1], "range_max": entry[2]}
                                for name, entry in ENTRIES.items()}))
    with ServoBusEmulator([calibrated_servo(name) for name in ENTRIES]) as bus, \
            open_device("feetech", so100, port=bus.port, calibration=path, reply_timeout_ms=REPLY_TIMEOUT_MS) as arm:
        readings = arm.read()
        for name, servo_id in SO100_MOTOR_IDS.items():
            lerobot = expected_reading((ACTUAL[servo_id] - ENTRIES[name][0]) % 4096, name)
            joint = so100.facts.lerobot_map[name]
            assert readings[name] == pytest.approx(joint.sign * lerobot + joint.zero_rad, abs=1e-12)
        target = readings["shoulder_pan"] + 0.3  # along the URDF axis: the servo, counting against it, goes down
        sent = arm.send({"shoulder_pan": target, "shoulder_lift": -1.0})
        assert sent["shoulder_pan"] == pytest.approx(target, abs=math.pi / 4095)
        assert sent["shoulder_lift"] == pytest.approx(-1.0, abs=math.pi / 4095)
        arm.read()  # sync writes get no reply: a round trip first, served after the write
        present = (ACTUAL[SO100_MOTOR_IDS["shoulder_pan"]] - ENTRIES["shoulder_pan"][0]) % 4096
        assert bus.servos[SO100_MOTOR_IDS["shoulder_pan"]].goal == round(present - 0.3 * 4095 / (2 * math.pi))


def test_backends_reading_lerobots_angles_need_the_robots_map(so100, tmp_path):
    bare = dataclasses.replace(so100, facts=dataclasses.replace(so100.facts, lerobot_map=None))
    with pytest.raises(BackendError, match=r"feetech.*no \[lerobot\] map"):
        open_device("feetech", bare, port="/dev/ttyACM0", calibration=write_calibration(tmp_path / "a.json"))


def test_options_are_checked(so100, tmp_path):
    with pytest.raises(BackendError, match="feetech.*port"):
        open_device("feetech", so100, calibration=tmp_path / "a.json")
    with pytest.raises(BackendError, match="unexpected keyword.*'speed'"):
        open_device("feetech", so100, port="x", robot_id="a", speed=3)
    with pytest.raises(BackendError, match="exactly one of calibration"):
        open_device("feetech", so100, port="x")
    with pytest.raises(BackendError, match="world"):
        open_device("sim", so100)


def test_lerobot_backend_needs_lerobot(so100, monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "lerobot", None)
    with pytest.raises(LeRobotUnavailableError, match="pip install lerobot"):
        open_device("lerobot", so100, port="/dev/ttyACM0", robot_id="arm7")


def test_a_device_for_another_robot_is_refused(so100):
    from types import SimpleNamespace

    world = SimpleNamespace(robot=SimpleNamespace(model=SimpleNamespace(joint_names=("a", "b"))))
    with pytest.raises(BackendError, match="drives joints"):
        open_device("sim", so100, world=world)

"""open_device: the backend registry and its errors."""

import json

import pytest

from fidex.service.actuator import BACKENDS, BackendError, open_device
from fidex.service.actuator.feetech import FeetechArm
from fidex.service.actuator.lerobot_backend import LeRobotUnavailableError
from fidex_graph.model.robots import load_robot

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
    assert isinstance(arm, FeetechArm) and arm.joint_names == so100.model.joint_names
    monkeypatch.setenv("HF_LEROBOT_CALIBRATION", str(tmp_path / "root"))
    write_calibration(tmp_path / "root" / "robots" / "so_follower" / "arm7.json")
    arm = open_device("feetech", so100, port="/dev/ttyACM0", robot_id="arm7")
    assert arm.calibration["gripper"].range_max == 4000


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

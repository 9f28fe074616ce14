"""LeRobot calibration files, the tick <-> radian conversion and the sign of applied offsets.

The servo is modelled here in one line, from FACTS.md: present = actual - homing_offset, LeRobot
degrees = (present - (range_min + range_max) / 2) * 360 / 4095.
"""

import json
import math
from dataclasses import asdict

import numpy as np
import pytest

from fidex.service.actuator.lerobot_calibration import (CalibrationError, MotorCalibration,
                                                  apply_offsets, calibration_path, calibration_root,
                                                  check_motor_map, load_calibration, rad_to_ticks,
                                                  save_calibration, ticks_to_rad)
from fidex_graph.model.robots import load_robot

SO100_MOTOR_IDS = load_robot("so100").facts.motor_ids  # robot.toml's bus ids

# A file as LeRobot writes one (json.dump, indent 4), with FACTS.md's example entry first.
LEROBOT_FILE = {
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -1000, "range_min": 758, "range_max": 3292},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": 1311, "range_min": 822, "range_max": 3140},
    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": -1519, "range_min": 850, "range_max": 3080},
    "wrist_flex": {"id": 4, "drive_mode": 0, "homing_offset": 977, "range_min": 870, "range_max": 3210},
    "wrist_roll": {"id": 5, "drive_mode": 0, "homing_offset": -1270, "range_min": 0, "range_max": 4095},
    "gripper": {"id": 6, "drive_mode": 0, "homing_offset": 1432, "range_min": 2025, "range_max": 3495},
}
HALF_TICK_RAD = math.pi / 4095


def lerobot_degrees(present, entry):
    return (present - (entry["range_min"] + entry["range_max"]) / 2) * 360 / 4095


@pytest.fixture
def calibration_file(tmp_path):
    path = tmp_path / "robots" / "so_follower" / "my_arm.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps(LEROBOT_FILE, indent=4))
    return path


def test_a_lerobot_file_loads_in_order(calibration_file):
    calibration = load_calibration(calibration_file)
    assert list(calibration) == list(LEROBOT_FILE)
    assert calibration["shoulder_pan"] == MotorCalibration(1, 0, -1000, 758, 3292)
    assert calibration["shoulder_pan"].mid_ticks == 2025.0
    assert calibration["wrist_roll"].full_turn and not calibration["gripper"].full_turn
    check_motor_map(calibration, SO100_MOTOR_IDS)


def test_saving_round_trips_and_keeps_a_backup(calibration_file):
    calibration = load_calibration(calibration_file)
    moved = apply_offsets(calibration, {"gripper": 0.5})
    backup = save_calibration(moved, calibration_file)
    assert backup == calibration_file.with_name("my_arm.json.bak")
    assert json.loads(backup.read_text()) == LEROBOT_FILE
    assert load_calibration(calibration_file) == moved
    written = json.loads(calibration_file.read_text())
    assert list(written) == list(LEROBOT_FILE) and list(written["gripper"]) == list(LEROBOT_FILE["gripper"])
    assert not calibration_file.with_name("my_arm.json.tmp").exists()
    fresh = calibration_file.with_name("new_arm.json")
    assert save_calibration(calibration, fresh) is None and load_calibration(fresh) == calibration


@pytest.mark.parametrize("text, words", [
    (None, "no such calibration file"),
    ("{not json", "cannot read"),
    ("[]", "JSON object"),
    (json.dumps({"gripper": {"id": 6, "drive_mode": 0, "homing_offset": 0, "range_min": 1}}), "exactly the fields"),
    (json.dumps({"gripper": {"id": 6, "drive_mode": 0, "homing_offset": 0.5, "range_min": 1, "range_max": 9}}),
     "must be an integer"),
    (json.dumps({"gripper": {"id": 6, "drive_mode": 0, "homing_offset": 2048, "range_min": 1, "range_max": 9}}),
     "sign-magnitude"),
    (json.dumps({"gripper": {"id": 6, "drive_mode": 0, "homing_offset": 0, "range_min": 9, "range_max": 9}}),
     "range_min < range_max"),
    (json.dumps({"gripper": {"id": 6, "drive_mode": 2, "homing_offset": 0, "range_min": 1, "range_max": 9}}),
     "drive_mode"),
])
def test_malformed_files_are_refused_with_the_file_named(tmp_path, text, words):
    path = tmp_path / "arm.json"
    if text is not None:
        path.write_text(text)
    with pytest.raises(CalibrationError, match=words) as raised:
        load_calibration(path)
    assert str(path) in str(raised.value)


def test_the_motor_map_is_lerobots():
    """robot.toml's motors for the SO-100 are LeRobot's SOFollower motor table."""
    assert SO100_MOTOR_IDS == {"shoulder_pan": 1, "shoulder_lift": 2, "elbow_flex": 3, "wrist_flex": 4,
                               "wrist_roll": 5, "gripper": 6}
    calibration = {name: MotorCalibration(**entry) for name, entry in LEROBOT_FILE.items()}
    with pytest.raises(CalibrationError, match="expected"):
        check_motor_map({k: v for k, v in calibration.items() if k != "gripper"}, SO100_MOTOR_IDS)
    with pytest.raises(CalibrationError, match="ids"):
        check_motor_map({**calibration, "gripper": MotorCalibration(7, 0, 0, 1, 9)}, SO100_MOTOR_IDS)


def test_calibration_paths_follow_lerobot():
    assert calibration_root({}).parts[-4:] == (".cache", "huggingface", "lerobot", "calibration")
    assert str(calibration_root({"HF_HOME": "/hf"})) == "/hf/lerobot/calibration"
    assert str(calibration_root({"XDG_CACHE_HOME": "/xdg"})) == "/xdg/huggingface/lerobot/calibration"
    assert str(calibration_root({"HF_LEROBOT_HOME": "/lr", "HF_HOME": "/hf"})) == "/lr/calibration"
    assert str(calibration_root({"HF_LEROBOT_CALIBRATION": "/cal", "HF_LEROBOT_HOME": "/lr"})) == "/cal"
    assert str(calibration_path("arm_1", environ={"HF_LEROBOT_CALIBRATION": "/cal"})) == \
        "/cal/robots/so_follower/arm_1.json"
    for bad in ("", "../x", "a/b", ".."):
        with pytest.raises(CalibrationError):
            calibration_path(bad)


def test_ticks_to_rad_is_lerobots_degrees_in_radians():
    entry = LEROBOT_FILE["shoulder_pan"]
    motor = MotorCalibration(**entry)
    for present in (0, 758, 2025, 2026, 3292, 4095):
        assert ticks_to_rad(present, motor) == pytest.approx(math.radians(lerobot_degrees(present, entry)), abs=1e-12)
    assert ticks_to_rad(2025, motor) == 0.0
    assert ticks_to_rad(2025 + 4095 / 4, motor) == pytest.approx(math.pi / 2)
    assert ticks_to_rad(-100, motor) < ticks_to_rad(0, motor)  # not clamped


def test_rad_to_ticks_is_the_nearest_tick():
    motor = MotorCalibration(**LEROBOT_FILE["gripper"])
    for angle in np.linspace(-3.0, 3.0, 101):
        ticks = rad_to_ticks(angle, motor)
        assert isinstance(ticks, int)
        assert abs(ticks_to_rad(ticks, motor) - angle) <= HALF_TICK_RAD + 1e-12


def raw_window(motor):
    """The raw encoder ticks the servo may move in: its position limits are the range, in present ticks."""
    return motor.range_min + motor.homing_offset, motor.range_max + motor.homing_offset


@pytest.mark.parametrize("signs", [{}, {"shoulder_pan": -1, "gripper": -1, "wrist_roll": -1}])
def test_an_offset_shifts_readings_by_itself_and_the_range_still_holds_the_motion(signs):
    """On the servo present = actual - H; with the new entry the same pose reads sign * offset more
    LeRobot degrees (a quarter tick; half a tick on the full-turn wrist_roll), and the servo's
    window, in raw ticks, still holds the whole recorded motion."""
    calibration = {name: MotorCalibration(**entry) for name, entry in LEROBOT_FILE.items()}
    rng = np.random.default_rng(7)
    offsets = {"shoulder_pan": 0.1, "shoulder_lift": -0.2, "elbow_flex": 0.004, "wrist_flex": -0.0001,
               "wrist_roll": 0.7, "gripper": -0.8}
    moved = apply_offsets(calibration, offsets, signs)
    for name, offset in offsets.items():
        old, new, sign = calibration[name], moved[name], signs.get(name, 1)
        assert new.id == old.id and new.drive_mode == (0 if sign == 1 else 1)
        tolerance = (2 if old.full_turn else 1) * HALF_TICK_RAD / 2 * 360 / (2 * math.pi)
        low, high = raw_window(old)
        for actual in rng.integers(low, high, 20):
            before = lerobot_degrees(actual - old.homing_offset, asdict(old))
            after = lerobot_degrees(actual - new.homing_offset, asdict(new))
            assert after - before == pytest.approx(sign * math.degrees(offset), abs=tolerance + 1e-9)
        if old.full_turn:  # LeRobot's whole turn: the range stays 0..4095, every position allowed
            assert (new.range_min, new.range_max) == (0, 4095)
            continue
        new_low, new_high = raw_window(new)
        assert new_low <= low and high <= new_high  # the recorded motion is still allowed...
        # ...and the window grows only by what moving its middle to the new zero takes
        assert (new_high - new_low) - (high - low) <= abs(offset) * 4095 / math.pi + 1
    # worked by hand: +0.1 rad is 65.17 ticks more degrees (-65.17 with sign -1); the raw window
    # -242..2292 must centre on that much lower (higher): -372..2292 (-242..2422), that is
    # 693..3357 present ticks under H -1000 - 65 (and under H -1000 + 65)
    expected = (0, -1065, 693, 3357) if not signs else (1, -935, 693, 3357)
    assert moved["shoulder_pan"] == MotorCalibration(1, *expected)
    assert calibration["shoulder_pan"].homing_offset == -1000  # the input is left alone


def test_offsets_beyond_the_register_or_the_encoder_are_refused():
    calibration = {name: MotorCalibration(**entry) for name, entry in LEROBOT_FILE.items()}
    with pytest.raises(CalibrationError, match="sign-magnitude"):
        apply_offsets(calibration, {"shoulder_pan": 1.7})  # H -1000 - 1108
    with pytest.raises(CalibrationError, match=r"\+-2047"):
        apply_offsets(calibration, {"shoulder_lift": -1.3})  # 1311 + 847 = 2158
    with pytest.raises(CalibrationError, match="wrap"):
        apply_offsets(calibration, {"gripper": 1.0})  # range_max 3495 + 652 passes 4095
    with pytest.raises(CalibrationError, match="wrap"):
        apply_offsets(calibration, {"shoulder_pan": -1.2})  # range_min 758 - 782 passes 0
    # wrist_roll's 0..4095 is LeRobot's "full turn", not a recorded range: no wrap check
    assert apply_offsets(calibration, {"wrist_roll": 0.7})["wrist_roll"].homing_offset == -1270 - 456
    with pytest.raises(CalibrationError, match="no motors named"):
        apply_offsets(calibration, {"jaw": 0.1})
    with pytest.raises(CalibrationError, match="not finite"):
        apply_offsets(calibration, {"gripper": math.nan})
    with pytest.raises(CalibrationError, match="must be \\+1 or -1"):
        apply_offsets(calibration, {"gripper": 0.1}, {"gripper": 2})
    assert apply_offsets(calibration, {}) == calibration

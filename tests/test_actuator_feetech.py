"""FeetechArm through the real feetech-servo-sdk code path, against servos emulated on a pty.

Expected values are worked from the emulated registers (tests/so100_bus.py), not with the code
under test. Sync writes get no reply, so a test reads once (a round trip, served in order) before
it looks at what a write left in the registers.
"""

import math

import pytest
import serial

from fidex.service.actuator.device import DeviceError
from fidex.service.actuator.feetech import FeetechArm, FeetechError, decode_sign_magnitude, encode_sign_magnitude
from servo_bus_emulator import (GOAL_POSITION, HOMING_OFFSET, MAX_LIMIT, MIN_LIMIT, PING, SYNC_READ,
                                SYNC_WRITE, EmulatedServo, ServoBusEmulator, packet)
from so100_bus import (ACTUAL, CALIBRATION, ENTRIES, REPLY_TIMEOUT_MS, SO100_MOTOR_IDS, TICK_RAD, calibrated_servo,
                       expected_reading)


def feetech_arm(port, **options):
    return FeetechArm(port, CALIBRATION, SO100_MOTOR_IDS, reply_timeout_ms=REPLY_TIMEOUT_MS, **options)


@pytest.fixture
def bus():
    with ServoBusEmulator([calibrated_servo(name) for name in ENTRIES]) as emulator:
        yield emulator


@pytest.fixture
def arm(bus):
    with feetech_arm(bus.port) as device:
        yield device


def test_connect_pings_all_six_then_holds_where_the_arm_is(bus):
    presents = {i: servo.present for i, servo in bus.servos.items()}
    for servo in bus.servos.values():
        servo.set_register(GOAL_POSITION, 100)  # a stale goal that torque-on must not jump to
    arm = feetech_arm(bus.port)
    arm.connect()
    assert arm.joint_names == tuple(SO100_MOTOR_IDS)
    assert [i for i, code, _ in bus.instructions if code == PING] == [1, 2, 3, 4, 5, 6]
    for servo in bus.servos.values():
        assert servo.torque and servo.goal == presents[servo.id]  # every joint rests inside its range
    assert {i: servo.present for i, servo in bus.servos.items()} == presents  # nothing moved
    arm.disconnect()
    assert not any(servo.torque for servo in bus.servos.values())
    arm.disconnect()  # twice is fine


def test_readings_are_the_registers_through_the_calibration(bus, arm):
    readings = arm.read()
    for name, servo_id in SO100_MOTOR_IDS.items():
        present = (ACTUAL[servo_id] - ENTRIES[name][0]) % 4096
        assert readings[name] == pytest.approx(expected_reading(present, name), abs=1e-12)
    assert any(code == SYNC_READ for _, code, _ in bus.instructions)


def test_goals_land_in_goal_position_in_ticks(bus, arm):
    sent = arm.send({"shoulder_pan": 0.5, "elbow_flex": -0.25})
    arm.read()
    # shoulder_pan mid 2025: 2025 + 0.5 * 4095 / 2 pi = 2350.87 -> 2351; elbow_flex mid 1965: 1802.07 -> 1802
    assert bus.servos[1].goal == 2351 and bus.servos[3].goal == 1802
    assert sent["shoulder_pan"] == pytest.approx(expected_reading(2351, "shoulder_pan"), abs=1e-12)
    assert abs(sent["shoulder_pan"] - 0.5) <= TICK_RAD / 2
    readings = arm.read()
    assert readings["shoulder_pan"] == pytest.approx(sent["shoulder_pan"], abs=1e-12)
    assert readings["elbow_flex"] == pytest.approx(sent["elbow_flex"], abs=1e-12)
    assert [code for _, code, _ in bus.instructions].count(SYNC_WRITE) == 2  # the hold at connect, this send


def test_the_other_joints_keep_their_goals(bus, arm):
    before = {i: servo.goal for i, servo in bus.servos.items()}
    arm.send({"gripper": 0.1})
    arm.read()
    assert {i: s.goal for i, s in bus.servos.items() if i != 6} == {i: g for i, g in before.items() if i != 6}


def test_goals_are_clamped_to_the_calibrated_range(bus, arm):
    sent = arm.send({"shoulder_lift": 10.0, "wrist_flex": -10.0})
    arm.read()
    assert bus.servos[2].goal == 3140 and bus.servos[4].goal == 870
    assert sent == {"shoulder_lift": pytest.approx(expected_reading(3140, "shoulder_lift")),
                    "wrist_flex": pytest.approx(expected_reading(870, "wrist_flex"))}


def test_bytes_a_cooked_tty_would_mangle_pass_through(bus, arm):
    # 0x0A13 and 0x0D11: newline, carriage return, XON/XOFF-like bytes in one goal each
    arm.send({"shoulder_pan": expected_reading(0x0A13, "shoulder_pan"),
              "wrist_roll": expected_reading(0x0D11, "wrist_roll")})
    arm.read()
    assert bus.servos[1].goal == 0x0A13 and bus.servos[5].goal == 0x0D11


def test_a_servo_that_lags_its_goal_reads_where_it_is():
    servos = [calibrated_servo(name, bias_ticks=-20 if name == "elbow_flex" else 0) for name in ENTRIES]
    with ServoBusEmulator(servos) as bus, feetech_arm(bus.port) as arm:
        sent = arm.send({"elbow_flex": 1.0})
        assert arm.read()["elbow_flex"] == pytest.approx(sent["elbow_flex"] - 20 * TICK_RAD, abs=1e-12)


def test_a_missing_servo_is_named(bus):
    with bus.lock:
        del bus.servos[4]
    with pytest.raises(FeetechError, match=rf"servo 4 \(wrist_flex\) does not answer on {bus.port}"):
        feetech_arm(bus.port).connect()
    with bus.lock:
        bus.servos[4] = calibrated_servo("wrist_flex")
    with feetech_arm(bus.port) as arm:  # the failed attempt closed the port
        assert len(arm.read()) == 6


def test_a_servo_of_another_model_is_refused():
    servos = [calibrated_servo(name, model_number=1284 if name == "gripper" else 777) for name in ENTRIES]
    with ServoBusEmulator(servos) as bus:
        with pytest.raises(FeetechError, match=r"servo 6 \(gripper\) .* is model 1284, not an STS3215 \(777\)"):
            feetech_arm(bus.port).connect()


def test_a_servo_falling_silent_times_out_with_its_name(bus, arm):
    with bus.lock:
        bus.servos[3].online = False
    with pytest.raises(FeetechError, match=r"servo 3 \(elbow_flex\): no reply \(timeout\)"):
        arm.read()


def test_a_missing_port_is_one_clear_line(tmp_path):
    with pytest.raises(FeetechError, match="no serial port") as raised:
        feetech_arm(str(tmp_path / "ttyACM9")).connect()
    assert "\n" not in str(raised.value)


def test_a_calibration_the_servos_do_not_hold_is_refused_then_written():
    servos = [EmulatedServo(i, actual=ACTUAL[i]) for i in range(1, 7)]  # factory state: offset 0, 0..4095
    with ServoBusEmulator(servos) as bus:
        with pytest.raises(FeetechError, match="hold another calibration: shoulder_pan .* write_calibration=True"):
            feetech_arm(bus.port).connect()
        with feetech_arm(bus.port, write_calibration=True) as arm:
            for name, servo_id in SO100_MOTOR_IDS.items():
                homing, low, high = ENTRIES[name]
                servo = bus.servos[servo_id]
                assert (servo.homing_offset, servo.read(MIN_LIMIT, 2), servo.read(MAX_LIMIT, 2)) == \
                    (homing, low.to_bytes(2, "little"), high.to_bytes(2, "little"))
            raw = int.from_bytes(bus.servos[1].read(HOMING_OFFSET, 2), "little")
            assert raw == 1000 | 0x800  # -1000 in sign-magnitude, sign in bit 11
            assert arm.read()["gripper"] == pytest.approx(expected_reading((3700 - 1432) % 4096, "gripper"))


def test_use_before_connect_and_bad_targets(bus, arm):
    idle = feetech_arm(bus.port)
    with pytest.raises(DeviceError, match="not connected"):
        idle.read()
    with pytest.raises(DeviceError, match="not connected"):
        idle.send({"gripper": 0.0})
    with pytest.raises(ValueError, match="no joints named"):
        arm.send({"jaw": 0.0})
    with pytest.raises(ValueError, match="not finite"):
        arm.send({"gripper": math.nan})
    assert arm.send({}) == {}
    with pytest.raises(DeviceError, match="already connected"):
        arm.connect()


def test_sign_magnitude_words():
    assert encode_sign_magnitude(-1000, 11) == 0x800 | 1000 and decode_sign_magnitude(0x800 | 1000, 11) == -1000
    assert decode_sign_magnitude(0x8000 | 5, 15) == -5 and decode_sign_magnitude(4095, 15) == 4095
    for value in range(-2047, 2048, 89):
        assert decode_sign_magnitude(encode_sign_magnitude(value, 11), 11) == value
    with pytest.raises(ValueError):
        encode_sign_magnitude(2048, 11)


# ----------------------------------------------------------------------------- the emulator itself

def exchange(port, data, expect):
    with serial.Serial(port, 1_000_000, timeout=0.2) as line:
        line.write(data)
        return line.read(expect)


def test_the_emulator_answers_a_ping_with_a_correct_status_packet(bus):
    assert exchange(bus.port, packet(3, PING), 6) == bytes([0xFF, 0xFF, 3, 2, 0, (~(3 + 2)) & 0xFF])


def test_the_emulator_skips_garbage_and_ignores_bad_checksums(bus):
    bad = bytearray(packet(3, PING))
    bad[-1] ^= 0xFF
    assert exchange(bus.port, bytes(bad), 6) == b""
    assert exchange(bus.port, b"\x00\xff\x13" + packet(5, PING), 6) == packet(5, 0)


def test_the_emulator_stops_cleanly():
    emulator = ServoBusEmulator([EmulatedServo(1)])
    with emulator:
        thread = emulator._thread
        assert thread.is_alive()
    assert not thread.is_alive()
    emulator.stop()

"""The SO-100's Feetech STS3215 servos on their serial bus, through feetech-servo-sdk (protocol 0).

Ticks are converted to radians exactly as LeRobot's degrees mode does (lerobot_calibration), from
the same calibration file, so this backend and LeRobot read an arm alike. Registers (FACTS.md
"Servos"), words little-endian:

| register | address | bytes | notes |
|---|---|---|---|
| Model_Number | 3 | 2 | 777 for an STS3215 |
| Min/Max_Position_Limit | 9 / 11 | 2 | the calibration's range_min / range_max (present ticks) |
| Homing_Offset | 31 | 2 | sign-magnitude, sign in bit 11: present = actual - offset |
| Torque_Enable | 40 | 1 | |
| Goal_Position | 42 | 2 | |
| Lock | 55 | 1 | 0 lets EEPROM writes (31, 9, 11) persist; LeRobot sets it back to 1 |
| Present_Position | 56 | 2 | sign in bit 15 |
"""

from __future__ import annotations

import errno
import logging
from collections.abc import Mapping

import scservo_sdk as scs
import serial

from fidex.service.actuator.device import ArmDevice, DeviceError, checked_targets
from fidex.service.actuator.lerobot_calibration import (
    Calibration, MotorCalibration, check_motor_map, rad_to_ticks, ticks_to_rad)

STS3215_MODEL = 777
ADDR_MIN_POSITION_LIMIT = 9
ADDR_MAX_POSITION_LIMIT = 11
ADDR_HOMING_OFFSET = 31
ADDR_TORQUE_ENABLE = 40
ADDR_GOAL_POSITION = 42
ADDR_LOCK = 55
ADDR_PRESENT_POSITION = 56
HOMING_SIGN_BIT = 11
POSITION_SIGN_BIT = 15
DEFAULT_BAUDRATE = 1_000_000  # LeRobot's and the servos' factory default
DEFAULT_REPLY_TIMEOUT_MS = 50.0  # LeRobot, too, allows 50 ms beyond the bytes' own time on the wire
PROTOCOL_END = 0  # protocol 0: STS series, little-endian words

logger = logging.getLogger(__name__)

_COMM_TEXT = {
    scs.COMM_RX_TIMEOUT: "no reply (timeout)",
    scs.COMM_RX_CORRUPT: "corrupt or partial reply",
    scs.COMM_TX_FAIL: "could not write the packet to the port",
    scs.COMM_PORT_BUSY: "port busy",
}


class FeetechError(DeviceError):
    """The servo bus failed or a servo is not what the calibration expects."""


def decode_sign_magnitude(value: int, sign_bit: int) -> int:
    """A register word whose bit `sign_bit` is the sign and the bits below it the magnitude."""
    magnitude = value & ((1 << sign_bit) - 1)
    return -magnitude if value & (1 << sign_bit) else magnitude


def encode_sign_magnitude(value: int, sign_bit: int) -> int:
    """The register word for `value`; ValueError if |value| needs the sign bit or more."""
    if abs(value) >= 1 << sign_bit:
        raise ValueError(f"{value} does not fit sign-magnitude with the sign in bit {sign_bit}")
    return (-value | 1 << sign_bit) if value < 0 else value


class _Port(scs.PortHandler):
    """The SDK's port with a chosen wait for replies: the SDK's own (2 x 16 ms + 2 ms) is short enough
    that a loaded machine (or a bus emulated in a thread) misses replies that did come."""

    def __init__(self, port_name: str, reply_timeout_ms: float):
        super().__init__(port_name)
        self.reply_timeout_ms = reply_timeout_ms

    def setPacketTimeout(self, packet_length):  # noqa: N802 (the SDK's name)
        self.packet_start_time = self.getCurrentTime()
        self.packet_timeout = self.tx_time_per_byte * packet_length + self.reply_timeout_ms


class FeetechArm(ArmDevice):
    """An SO-100 or SO-101 whose servos answer on one serial port, read and driven through a LeRobot calibration.

    port: the serial device (e.g. /dev/ttyACM0). calibration: the arm's LeRobot calibration, motors
    named as the URDF joints at the ids of `motor_ids` (robot.toml's `motors`). The servos must hold that calibration in their registers
    (LeRobot writes it when it calibrates); with `write_calibration` connect writes it into them
    first, with torque off, so the arm must be resting or supported. On disconnect torque goes off,
    as in LeRobot, unless `disable_torque_on_disconnect` is False. A servo that has not answered
    `reply_timeout_ms` (ms) after a request has gone out is taken as silent.
    """

    def __init__(self, port: str, calibration: Mapping[str, MotorCalibration], motor_ids: Mapping[str, int], *,
                 baudrate: int = DEFAULT_BAUDRATE, write_calibration: bool = False,
                 disable_torque_on_disconnect: bool = True, reply_timeout_ms: float = DEFAULT_REPLY_TIMEOUT_MS):
        check_motor_map(calibration, motor_ids)
        self.port = port
        self.baudrate = baudrate
        self.reply_timeout_ms = reply_timeout_ms
        self.calibration: Calibration = dict(sorted(calibration.items(), key=lambda item: item[1].id))
        self.joint_names = tuple(self.calibration)
        self.write_calibration = write_calibration
        self.disable_torque_on_disconnect = disable_torque_on_disconnect
        self._port: _Port | None = None
        self._packets = None
        self._reader: scs.GroupSyncRead | None = None

    # ------------------------------------------------------------ ArmDevice

    def connect(self) -> None:
        if self._port is not None:
            raise DeviceError(f"{self.port} is already connected")
        port = _Port(self.port, self.reply_timeout_ms)
        try:
            # setBaudRate opens the port at that rate; the SDK's openPort() would open at 1 Mbaud.
            opened = port.setBaudRate(self.baudrate)
        except serial.SerialException as error:
            if error.errno == errno.ENOENT:
                raise FeetechError(f"no serial port {self.port} (is the arm's USB adapter plugged in?)") from None
            raise FeetechError(f"cannot open serial port {self.port}: {error}") from None
        if not opened:
            raise FeetechError(f"baud rate {self.baudrate} is not one feetech-servo-sdk supports")
        self._port, self._packets = port, scs.PacketHandler(PROTOCOL_END)
        try:
            self._ping_all()
            if self.write_calibration:
                self._write_calibration()
            self._check_calibration()
            self._reader = scs.GroupSyncRead(port, self._packets, ADDR_PRESENT_POSITION, 2)
            for motor in self.calibration.values():
                self._reader.addParam(motor.id)
            self._hold_and_enable()
        except BaseException:
            self._close()
            raise

    def read(self) -> dict[str, float]:
        return {name: ticks_to_rad(ticks, self.calibration[name]) for name, ticks in self._present_ticks().items()}

    def send(self, targets: Mapping[str, float]) -> dict[str, float]:
        self._connected()
        targets = checked_targets(targets, self.joint_names)
        goals = {name: self._goal_ticks(angle, self.calibration[name]) for name, angle in targets.items()}
        self._write_goals(goals)
        return {name: ticks_to_rad(ticks, self.calibration[name]) for name, ticks in goals.items()}

    def disconnect(self) -> None:
        if self._port is None:
            return
        try:
            if self.disable_torque_on_disconnect:
                for name, motor in self.calibration.items():
                    result, _ = self._packets.write1ByteTxRx(self._port, motor.id, ADDR_TORQUE_ENABLE, 0)
                    if result != scs.COMM_SUCCESS:
                        logger.warning("torque off failed on servo %d (%s): %s", motor.id, name, self._comm(result))
        finally:
            self._close()

    # ------------------------------------------------------------ internals

    def _connected(self) -> None:
        if self._port is None:
            raise DeviceError(f"{self.port} is not connected: call connect() first")

    def _close(self) -> None:
        self._port.closePort()
        self._port = self._packets = self._reader = None

    def _comm(self, result: int) -> str:
        return _COMM_TEXT.get(result) or self._packets.getTxRxResult(result)

    def _check(self, result: int, error: int, doing: str, name: str) -> None:
        motor = self.calibration[name]
        if result != scs.COMM_SUCCESS:
            raise FeetechError(f"{doing} servo {motor.id} ({name}) on {self.port}: {self._comm(result)}")
        if error:
            raise FeetechError(f"{doing} servo {motor.id} ({name}) on {self.port}: servo reports "
                               f"{self._packets.getRxPacketError(error) or f'error 0x{error:02x}'}")

    def _ping_all(self) -> None:
        for name, motor in self.calibration.items():
            model, result, error = self._packets.ping(self._port, motor.id)
            if result == scs.COMM_RX_TIMEOUT:
                raise FeetechError(f"servo {motor.id} ({name}) does not answer on {self.port}: "
                                   "check its cable, its power and its id")
            self._check(result, error, "pinging", name)
            if model != STS3215_MODEL:
                raise FeetechError(f"servo {motor.id} ({name}) on {self.port} is model {model}, "
                                   f"not an STS3215 ({STS3215_MODEL})")

    def _read_word(self, name: str, address: int) -> int:
        value, result, error = self._packets.read2ByteTxRx(self._port, self.calibration[name].id, address)
        self._check(result, error, f"reading register {address} of", name)
        return value

    def _write(self, name: str, address: int, value: int, size: int) -> None:
        write = self._packets.write1ByteTxRx if size == 1 else self._packets.write2ByteTxRx
        result, error = write(self._port, self.calibration[name].id, address, value)
        self._check(result, error, f"writing register {address} of", name)

    def _write_calibration(self) -> None:
        for name, motor in self.calibration.items():
            self._write(name, ADDR_TORQUE_ENABLE, 0, 1)
            self._write(name, ADDR_LOCK, 0, 1)
            self._write(name, ADDR_HOMING_OFFSET, encode_sign_magnitude(motor.homing_offset, HOMING_SIGN_BIT), 2)
            self._write(name, ADDR_MIN_POSITION_LIMIT, motor.range_min, 2)
            self._write(name, ADDR_MAX_POSITION_LIMIT, motor.range_max, 2)
            self._write(name, ADDR_LOCK, 1, 1)

    def _check_calibration(self) -> None:
        differ = []
        for name, motor in self.calibration.items():
            held = (decode_sign_magnitude(self._read_word(name, ADDR_HOMING_OFFSET), HOMING_SIGN_BIT),
                    self._read_word(name, ADDR_MIN_POSITION_LIMIT), self._read_word(name, ADDR_MAX_POSITION_LIMIT))
            if held != (motor.homing_offset, motor.range_min, motor.range_max):
                differ.append(f"{name} (id {motor.id}) holds homing {held[0]}, range {held[1]}..{held[2]} "
                              f"but the file says {motor.homing_offset}, {motor.range_min}..{motor.range_max}")
        if differ:
            raise FeetechError(f"servos on {self.port} hold another calibration: {'; '.join(differ)}; write the "
                               "file into them (FeetechArm(..., write_calibration=True), torque off while writing)")

    def _hold_and_enable(self) -> None:
        """Goal = present (within the range) before torque on, so the arm does not jump to a stale goal."""
        present = self._present_ticks()
        self._write_goals({name: min(max(ticks, self.calibration[name].range_min), self.calibration[name].range_max)
                           for name, ticks in present.items()})
        for name in self.calibration:
            self._write(name, ADDR_TORQUE_ENABLE, 1, 1)

    def _present_ticks(self) -> dict[str, int]:
        self._connected()
        result = self._reader.txRxPacket()
        if result != scs.COMM_SUCCESS:
            # The SDK stops at the first servo that fails and keeps older data for those after it.
            silent = next((f"servo {motor.id} ({name}): " for name, motor in self.calibration.items()
                           if not self._reader.isAvailable(motor.id, ADDR_PRESENT_POSITION, 2)), "")
            raise FeetechError(f"reading positions on {self.port}: {silent}{self._comm(result)}")
        return {name: decode_sign_magnitude(self._reader.getData(motor.id, ADDR_PRESENT_POSITION, 2), POSITION_SIGN_BIT)
                for name, motor in self.calibration.items()}

    @staticmethod
    def _goal_ticks(angle_rad: float, motor: MotorCalibration) -> int:
        """The goal (present ticks) for a target (rad), clamped to the calibration's range as the servo would."""
        return min(max(rad_to_ticks(angle_rad, motor), motor.range_min), motor.range_max)

    def _write_goals(self, goals: Mapping[str, int]) -> None:
        if not goals:
            return
        writer = scs.GroupSyncWrite(self._port, self._packets, ADDR_GOAL_POSITION, 2)
        for name, ticks in goals.items():
            writer.addParam(self.calibration[name].id, [ticks & 0xFF, ticks >> 8])
        result = writer.txPacket()
        if result != scs.COMM_SUCCESS:
            raise FeetechError(f"writing goals on {self.port}: {self._comm(result)}")

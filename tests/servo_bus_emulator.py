"""Test-only fake: a bus of Feetech STS3215 servos behind a pseudo-terminal.

The servos answer protocol 0 packets (0xFF 0xFF id length instruction params checksum, checksum =
~(id + length + instruction + params) & 0xFF) on the master side of a pty; code under test opens
`bus.port`, the slave tty, as it would a USB serial adapter. Written from the packet format and
register map in FACTS.md, independently of the code it tests (its sign-magnitude and byte order
are its own).

Each servo is a 256-byte register table (little-endian words) plus a raw encoder count `actual`:
- Model_Number (3) is 777 unless told otherwise;
- Present_Position (56) = (actual - Homing_Offset) mod 4096, Homing_Offset (31) sign-magnitude
  with the sign in bit 11;
- with Torque_Enable (40) on, `actual` jumps to where the goal asks, the goal (42) first clamped to
  the angle limits (9, 11), then off by the servo's `bias_ticks` (load, play) — no dynamics;
- at power-on (`power_on`, also on construction) torque is off and Goal_Position holds the present
  position, as a real servo starts: a driver that enables torque without writing a goal first
  (LeRobot's SOFollower does) then holds the arm where it is.
"""

from __future__ import annotations

import os
import select
import threading
import tty
from dataclasses import dataclass, field

PING, READ, WRITE, SYNC_READ, SYNC_WRITE = 0x01, 0x02, 0x03, 0x82, 0x83
BROADCAST = 0xFE
MODEL_NUMBER, MIN_LIMIT, MAX_LIMIT, HOMING_OFFSET = 3, 9, 11, 31
TORQUE_ENABLE, GOAL_POSITION, PRESENT_POSITION = 40, 42, 56
TICKS = 4096


def checksum(body: bytes) -> int:
    """Protocol 0 checksum of id, length, instruction/error and parameters."""
    return ~sum(body) & 0xFF


def packet(servo_id: int, code: int, params: bytes = b"") -> bytes:
    """An instruction (or, with an error byte as `code`, a status) packet."""
    body = bytes([servo_id, len(params) + 2, code]) + params
    return b"\xff\xff" + body + bytes([checksum(body)])


@dataclass
class EmulatedServo:
    """One STS3215: its register table and its raw encoder count (ticks, 0..4095)."""

    id: int
    actual: int = 2048  # raw encoder count before the homing offset (ticks)
    bias_ticks: int = 0  # under torque the servo settles this far past its goal (ticks)
    model_number: int = 777
    online: bool = True  # False: deaf and mute, as if unplugged
    registers: bytearray = field(default_factory=lambda: bytearray(256), repr=False)

    def __post_init__(self):
        self.registers[5] = self.id
        self._put(MODEL_NUMBER, self.model_number)
        self._put(MAX_LIMIT, TICKS - 1)
        self.power_on()

    # ----- what a test inspects

    @property
    def goal(self) -> int:
        return self._word(GOAL_POSITION)

    @property
    def present(self) -> int:
        return (self.actual - self.homing_offset) % TICKS

    @property
    def homing_offset(self) -> int:
        raw = self._word(HOMING_OFFSET)
        return -(raw & 0x7FF) if raw & 0x800 else raw & 0x7FF

    @property
    def torque(self) -> bool:
        return bool(self.registers[TORQUE_ENABLE])

    def power_on(self) -> None:
        """Start as a servo does when powered: torque off, Goal_Position at the present position.
        Call it again after changing the stored calibration, as a power cycle would."""
        self.registers[TORQUE_ENABLE] = 0
        self._put(GOAL_POSITION, self.present)

    def set_register(self, address: int, value: int) -> None:
        """Store a word (homing offsets sign-magnitude) as if written on the bus."""
        if address == HOMING_OFFSET and value < 0:
            value = -value | 0x800
        self.write(address, value.to_bytes(2, "little"))

    # ----- what the bus does

    def read(self, address: int, length: int) -> bytes:
        self._put(PRESENT_POSITION, self.present)
        return bytes(self.registers[address:address + length])

    def write(self, address: int, data: bytes) -> None:
        self.registers[address:address + len(data)] = data
        if self.torque:
            goal = min(max(self.goal, self._word(MIN_LIMIT)), self._word(MAX_LIMIT))
            self.actual = (goal + self.homing_offset + self.bias_ticks) % TICKS

    def _word(self, address: int) -> int:
        return int.from_bytes(self.registers[address:address + 2], "little")

    def _put(self, address: int, value: int) -> None:
        self.registers[address:address + 2] = value.to_bytes(2, "little")


class ServoBusEmulator:
    """Servos answering on a pty in a background thread; a context manager that starts and stops it.

    `instructions` logs every well-formed packet received as (id, instruction, params).
    """

    def __init__(self, servos: list[EmulatedServo]):
        self.servos = {servo.id: servo for servo in servos}
        self.instructions: list[tuple[int, int, bytes]] = []
        self.lock = threading.Lock()  # hold it to change servos while the bus runs
        self._master, self._slave = os.openpty()
        # A new pty is cooked: it turns 0x0A into 0x0D 0x0A and echoes what the servos send back to
        # them. pyserial makes the tty raw when it opens it; this covers any client that does not.
        tty.setraw(self._slave)
        self.port = os.ttyname(self._slave)
        self._wake_read, self._wake_write = os.pipe()
        self._thread = threading.Thread(target=self._serve, name="servo-bus-emulator", daemon=True)

    def __enter__(self) -> "ServoBusEmulator":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def stop(self) -> None:
        """Stop serving and close the pty; idempotent."""
        if self._thread.is_alive():
            os.write(self._wake_write, b"x")
            self._thread.join(timeout=5)
        for fd in (self._master, self._slave, self._wake_read, self._wake_write):
            try:
                os.close(fd)
            except OSError:
                pass
        self._master = self._slave = self._wake_read = self._wake_write = -1

    def _serve(self) -> None:
        pending = bytearray()
        while True:
            ready, _, _ = select.select([self._master, self._wake_read], [], [])
            if self._wake_read in ready:
                return
            pending += os.read(self._master, 4096)
            for servo_id, code, params in self._take_packets(pending):
                with self.lock:
                    self.instructions.append((servo_id, code, params))
                    reply = self._answer(servo_id, code, params)
                if reply:
                    os.write(self._master, reply)

    @staticmethod
    def _take_packets(pending: bytearray):
        """Yield complete, checksum-valid packets from the front of `pending`, resyncing on garbage."""
        while True:
            start = pending.find(b"\xff\xff")
            if start < 0:
                del pending[:-1 if pending.endswith(b"\xff") else len(pending)]
                return
            del pending[:start]
            if len(pending) < 4:
                return
            servo_id, length = pending[2], pending[3]
            if servo_id == 0xFF or length < 2:
                del pending[0]
                continue
            if len(pending) < length + 4:
                return
            body, check = bytes(pending[2:length + 3]), pending[length + 3]
            if check != checksum(body):
                del pending[0]  # a real servo ignores it; the sender times out
                continue
            del pending[:length + 4]
            yield servo_id, body[2], body[3:]

    def _answer(self, servo_id: int, code: int, params: bytes) -> bytes:
        if code == SYNC_READ and servo_id == BROADCAST:
            address, length, ids = params[0], params[1], params[2:]
            return b"".join(packet(i, 0, self.servos[i].read(address, length)) for i in ids if self._hears(i))
        if code == SYNC_WRITE and servo_id == BROADCAST:
            address, length, body = params[0], params[1], params[2:]
            for k in range(0, len(body) - length, length + 1):
                if self._hears(body[k]):
                    self.servos[body[k]].write(address, body[k + 1:k + 1 + length])
            return b""
        if not self._hears(servo_id):
            return b""
        servo = self.servos[servo_id]
        if code == PING:
            return packet(servo_id, 0)
        if code == READ:
            return packet(servo_id, 0, servo.read(params[0], params[1]))
        if code == WRITE:
            servo.write(params[0], params[1:])
            return packet(servo_id, 0)
        return b""

    def _hears(self, servo_id: int) -> bool:
        return servo_id in self.servos and self.servos[servo_id].online

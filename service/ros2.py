"""Joint angles as a ROS 2 sensor_msgs/msg/JointState, the way rmw_zenoh puts one on Zenoh.

rmw_zenoh publishes a topic on the key `<domain id>/<topic without its outer slashes>/<DDS type
name>/<type hash>`, with the message serialised as CDR (little endian, after a 4-byte
encapsulation header) and an attachment it requires on every sample: the sequence number, the
source timestamp (ns) and the publisher's 16-byte GID, in zenoh-ext serialisation. Nothing of
ROS 2 is needed to produce this; the encoder below is plain `struct` packing.

The type hash is the REP-2011 RIHS01 digest of the type description. ROS 2 Jazzy (and later)
put it in the key; Humble has none and uses the literal TypeHashNotSupported.
"""

from __future__ import annotations

import os
import struct
import time

import zenoh

JOINT_STATE_DDS_TYPE = "sensor_msgs::msg::dds_::JointState_"
# RIHS01 of sensor_msgs/msg/JointState, the same in Iron through Lyrical; docs/protocol.md says how it was checked.
JOINT_STATE_TYPE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
TYPE_HASH_NOT_SUPPORTED = "TypeHashNotSupported"  # what Humble's rmw_zenoh puts in the key instead
CDR_LE_HEADER = b"\x00\x01\x00\x00"  # encapsulation CDR_LE, options 0
GID_SIZE = 16  # RMW_GID_STORAGE_SIZE since Iron


def topic_key(topic: str, domain_id: int = 0, type_hash: str = JOINT_STATE_TYPE_HASH,
              dds_type: str = JOINT_STATE_DDS_TYPE) -> str:
    """The Zenoh key rmw_zenoh uses for a ROS 2 topic (e.g. "/joint_states") in a domain."""
    name = topic.strip("/")
    if not name or "//" in name or any(c in name for c in "*$?#"):
        raise ValueError(f"{topic!r} is not a ROS 2 topic name")
    if not 0 <= domain_id <= 232:
        raise ValueError(f"ROS domain id {domain_id} is outside 0..232")
    return f"{domain_id}/{name}/{dds_type}/{type_hash}"


class _CdrWriter:
    """Classic CDR, little endian: each primitive aligned to its size, counted from after the header."""

    def __init__(self):
        self._buffer = bytearray(CDR_LE_HEADER)

    def _align(self, size: int) -> None:
        self._buffer.extend(b"\x00" * (-(len(self._buffer) - len(CDR_LE_HEADER)) % size))

    def pack(self, fmt: str, size: int, *values) -> None:
        self._align(size)
        self._buffer.extend(struct.pack("<" + fmt, *values))

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\x00"
        self.pack("I", 4, len(data))
        self._buffer.extend(data)

    def doubles(self, values) -> None:
        values = [float(v) for v in values]
        self.pack("I", 4, len(values))
        if values:
            self.pack(f"{len(values)}d", 8, *values)

    def bytes(self) -> bytes:
        return bytes(self._buffer)


def encode_joint_state(stamp_s: float, names: list[str], positions: list[float], velocities: list[float] = (),
                       efforts: list[float] = (), frame_id: str = "") -> bytes:
    """sensor_msgs/msg/JointState as CDR bytes: header (stamp in s, UNIX; frame_id), joint names,
    positions (rad), velocities (rad/s) and efforts (N m); empty lists mean "not measured"."""
    if len(positions) != len(names):
        raise ValueError(f"{len(names)} joint names but {len(positions)} positions")
    seconds = int(stamp_s // 1)
    nanoseconds = min(int(round((stamp_s - seconds) * 1e9)), 999_999_999)
    writer = _CdrWriter()
    writer.pack("iI", 4, seconds, nanoseconds)  # builtin_interfaces/Time: int32 sec, uint32 nanosec
    writer.string(frame_id)
    writer.pack("I", 4, len(names))
    for name in names:
        writer.string(name)
    writer.doubles(positions)
    writer.doubles(velocities)
    writer.doubles(efforts)
    return writer.bytes()


def rmw_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh reads from every sample (it drops samples without one): int64
    sequence number, int64 source timestamp (ns), then the GID as a zenoh-ext sequence (LEB128
    length, here one byte, then the bytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(gid)}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, GID_SIZE) + bytes(gid)


class JointStatePublisher:
    """Publishes joint angles as JointState on one ROS 2 topic over an open Zenoh session.

    It declares no rmw_zenoh graph tokens, so ROS 2 tools see the data (`ros2 topic echo TOPIC
    sensor_msgs/msg/JointState`) but do not list the topic."""

    def __init__(self, session: zenoh.Session, topic: str = "/joint_states", domain_id: int = 0,
                 type_hash: str = JOINT_STATE_TYPE_HASH, frame_id: str = ""):
        self.key = topic_key(topic, domain_id, type_hash)
        self.frame_id = frame_id
        self._gid = os.urandom(GID_SIZE)
        self._sequence = 0
        self._publisher = session.declare_publisher(self.key, encoding=zenoh.Encoding.APPLICATION_CDR, express=True)

    def publish(self, stamp_s: float, joints: dict[str, float]) -> None:
        """One JointState of `joints` (rad by name) stamped `stamp_s` (s, UNIX)."""
        self._sequence += 1
        payload = encode_joint_state(stamp_s, list(joints), list(joints.values()), frame_id=self.frame_id)
        self._publisher.put(payload, attachment=rmw_attachment(self._sequence, time.time_ns(), self._gid))

    def close(self) -> None:
        self._publisher.undeclare()

"""Joint angles as a ROS 2 sensor_msgs/msg/JointState, and each object's pose as a
geometry_msgs/msg/PoseWithCovarianceStamped, the way rmw_zenoh puts them on Zenoh.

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

import numpy as np
import zenoh

JOINT_STATE_DDS_TYPE = "sensor_msgs::msg::dds_::JointState_"
# RIHS01 of sensor_msgs/msg/JointState, the same in Iron through Lyrical; docs/protocol.md says how it was checked.
JOINT_STATE_TYPE_HASH = "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
POSE_DDS_TYPE = "geometry_msgs::msg::dds_::PoseWithCovarianceStamped_"
# RIHS01 of geometry_msgs/msg/PoseWithCovarianceStamped as rosbags' Jazzy store computes it (the same
# store gives JOINT_STATE_TYPE_HASH above).
POSE_TYPE_HASH = "RIHS01_26432f9803e43727d3c8f668d1fdb3c630f548af631e2f4e31382371bfea3b6e"
OBJECT_TOPIC = "/fidex/objects/{name}"  # an object's pose topic; its name with what ROS refuses made "_"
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


def encode_pose_with_covariance(stamp_s: float, frame_id: str, base_T_object: np.ndarray,
                                covariance: np.ndarray) -> bytes:
    """geometry_msgs/msg/PoseWithCovarianceStamped as CDR bytes: `base_T_object` (4x4, m) in
    `frame_id`, and its 6x6 `covariance` in fidex's tangent (base_T_object . Exp(xi), rotation then
    translation, in the object frame) turned into ROS's: (x, y, z, rotation about X, Y, Z), in the
    frame of the header."""
    rotation = np.asarray(base_T_object, float)[:3, :3]
    # Right perturbation xi = (omega, v) moves the pose by (R omega, R v) in the base frame.
    to_base = np.zeros((6, 6))
    to_base[:3, 3:], to_base[3:, :3] = rotation, rotation  # ROS's order: translation first
    ros_covariance = to_base @ np.asarray(covariance, float) @ to_base.T
    seconds = int(stamp_s // 1)
    nanoseconds = min(int(round((stamp_s - seconds) * 1e9)), 999_999_999)
    writer = _CdrWriter()
    writer.pack("iI", 4, seconds, nanoseconds)
    writer.string(frame_id)
    writer.pack("3d", 8, *np.asarray(base_T_object, float)[:3, 3])
    writer.pack("4d", 8, *quaternion_xyzw(rotation))
    writer.pack("36d", 8, *ros_covariance.ravel())
    return writer.bytes()


def quaternion_xyzw(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (from its largest diagonal term,
    which keeps the division well away from zero)."""
    r = np.asarray(rotation, float)
    trace = np.trace(r)
    candidates = [trace, r[0, 0], r[1, 1], r[2, 2]]
    k = int(np.argmax(candidates))
    if k == 0:
        w = np.sqrt(1.0 + trace) / 2
        q = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (4 * w)
        out = np.array([*q, w])
    else:
        i, j, m = k - 1, k % 3, (k + 1) % 3
        q = np.zeros(4)
        q[i] = np.sqrt(1.0 + r[i, i] - r[j, j] - r[m, m]) / 2
        q[j] = (r[j, i] + r[i, j]) / (4 * q[i])
        q[m] = (r[m, i] + r[i, m]) / (4 * q[i])
        q[3] = (r[m, j] - r[j, m]) / (4 * q[i])
        out = q
    return out if out[3] >= 0 else -out


def object_topic(name: str) -> str:
    """The ROS 2 topic an object's pose goes on: OBJECT_TOPIC with every character ROS does not take
    in a name (anything but letters, digits and "_") made "_"."""
    return OBJECT_TOPIC.format(name="".join(c if c.isalnum() or c == "_" else "_" for c in name))


def rmw_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """The attachment rmw_zenoh reads from every sample (it drops samples without one): int64
    sequence number, int64 source timestamp (ns), then the GID as a zenoh-ext sequence (LEB128
    length, here one byte, then the bytes)."""
    if len(gid) != GID_SIZE:
        raise ValueError(f"a GID has {GID_SIZE} bytes, not {len(gid)}")
    return struct.pack("<qqB", sequence_number, source_timestamp_ns, GID_SIZE) + bytes(gid)


class _RmwPublisher:
    """One ROS 2 topic's samples as rmw_zenoh sends them: CDR payload, the attachment it requires.

    It declares no rmw_zenoh graph tokens, so ROS 2 tools see the data (`ros2 topic echo TOPIC
    TYPE`) but do not list the topic."""

    def __init__(self, session: zenoh.Session, key: str):
        self.key = key
        self._gid = os.urandom(GID_SIZE)
        self._sequence = 0
        self._publisher = session.declare_publisher(key, encoding=zenoh.Encoding.APPLICATION_CDR, express=True)

    def put(self, payload: bytes) -> None:
        self._sequence += 1
        self._publisher.put(payload, attachment=rmw_attachment(self._sequence, time.time_ns(), self._gid))

    def close(self) -> None:
        self._publisher.undeclare()


class JointStatePublisher(_RmwPublisher):
    """Publishes joint angles as JointState on one ROS 2 topic over an open Zenoh session."""

    def __init__(self, session: zenoh.Session, topic: str = "/joint_states", domain_id: int = 0,
                 type_hash: str = JOINT_STATE_TYPE_HASH, frame_id: str = ""):
        super().__init__(session, topic_key(topic, domain_id, type_hash))
        self.frame_id = frame_id

    def publish(self, stamp_s: float, joints: dict[str, float]) -> None:
        """One JointState of `joints` (rad by name) stamped `stamp_s` (s, UNIX)."""
        self.put(encode_joint_state(stamp_s, list(joints), list(joints.values()), frame_id=self.frame_id))


class PosePublisher(_RmwPublisher):
    """Publishes a pose with its covariance as PoseWithCovarianceStamped on one ROS 2 topic."""

    def __init__(self, session: zenoh.Session, topic: str, frame_id: str, domain_id: int = 0,
                 type_hash: str = POSE_TYPE_HASH):
        super().__init__(session, topic_key(topic, domain_id, type_hash, POSE_DDS_TYPE))
        self.frame_id = frame_id

    def publish(self, stamp_s: float, base_T_object: np.ndarray, covariance: np.ndarray) -> None:
        """One pose (4x4, m, in `frame_id`) with its 6x6 covariance in fidex's tangent, stamped `stamp_s`."""
        self.put(encode_pose_with_covariance(stamp_s, self.frame_id, base_T_object, covariance))

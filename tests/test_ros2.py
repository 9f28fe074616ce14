"""The ROS 2 output, checked with independent decoders: rosbags for the CDR message and the type
hash, zenoh-ext for rmw_zenoh's attachment, and a real Zenoh subscriber on loopback."""

import argparse
import socket
import threading

import numpy as np
import pytest
import zenoh
import zenoh.ext
from rosbags.typesys import Stores, get_typestore

from fidex.service.ros2 import (JOINT_STATE_TYPE_HASH, JointStatePublisher, encode_joint_state, rmw_attachment,
                          topic_key)
from fidex.service.zenoh_args import add_zenoh_arguments, zenoh_config

JOINT_STATE = "sensor_msgs/msg/JointState"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def test_the_type_hash_is_the_one_rosbags_computes_for_jazzy():
    assert TYPESTORE.hash_rihs01(JOINT_STATE) == JOINT_STATE_TYPE_HASH


def test_keys_follow_rmw_zenoh():
    assert topic_key("/joint_states") == f"0/joint_states/sensor_msgs::msg::dds_::JointState_/{JOINT_STATE_TYPE_HASH}"
    assert topic_key("/fidex/so100/joints/", 7, "TypeHashNotSupported") == \
        "7/fidex/so100/joints/sensor_msgs::msg::dds_::JointState_/TypeHashNotSupported"
    for bad in ("", "/", "a//b", "joints/*"):
        with pytest.raises(ValueError):
            topic_key(bad)
    with pytest.raises(ValueError, match="domain"):
        topic_key("/joint_states", 300)


@pytest.mark.parametrize("names, positions, velocities, frame_id", [
    (["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"],
     [0.1, -1.5, 1.4, 0.7, -0.2, 0.05], [], ""),
    (["a", "bb", "ccc"], [1.0, 2.0, 3.0], [0.5, -0.5, 0.0], "base"),  # odd lengths: padding before doubles
    ([], [], [], "x"),
])
def test_rosbags_decodes_the_cdr(names, positions, velocities, frame_id):
    stamp = 1_712_345_678.123456789
    payload = encode_joint_state(stamp, names, positions, velocities, frame_id=frame_id)
    assert payload[:4] == b"\x00\x01\x00\x00"
    message = TYPESTORE.deserialize_cdr(payload, JOINT_STATE)
    assert message.header.stamp.sec == 1_712_345_678
    assert abs(message.header.stamp.nanosec - 123_456_789) < 1_000  # a float stamp holds ~0.2 us
    assert message.header.frame_id == frame_id
    assert message.name == names
    np.testing.assert_array_equal(message.position, positions)
    np.testing.assert_array_equal(message.velocity, velocities)
    assert len(message.effort) == 0
    assert bytes(TYPESTORE.serialize_cdr(message, JOINT_STATE)) == payload  # byte for byte, padding included


def test_mismatched_lengths_are_refused():
    with pytest.raises(ValueError, match="positions"):
        encode_joint_state(0.0, ["a", "b"], [1.0])


def test_zenoh_ext_reads_the_attachment_as_rmw_zenoh_lays_it_out():
    gid = bytes(range(16))
    attachment = rmw_attachment(42, 1_700_000_000_123_456_789, gid)
    decoded = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes], zenoh.ZBytes(attachment))
    assert decoded == (42, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError, match="16 bytes"):
        rmw_attachment(1, 1, b"short")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(*argv: str) -> zenoh.Config:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    return zenoh_config(parser.parse_args(list(argv)))


def test_a_subscriber_on_the_ros_key_receives_joint_states():
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with zenoh.open(_config("-l", endpoint)) as publishing, zenoh.open(_config("-l", "tcp/127.0.0.1:0",
                                                                                   "-e", endpoint)) as listening:
        received = []
        arrived = threading.Event()

        def on_sample(sample):
            received.append(sample)
            arrived.set()

        publisher = JointStatePublisher(publishing, "/fidex/so100/joint_states", domain_id=3)
        with listening.declare_subscriber(publisher.key, on_sample):
            for _ in range(50):  # until the subscription has reached the publisher
                publisher.publish(1_700_000_000.5, {"elbow_flex": 1.25, "gripper": 0.5})
                if arrived.wait(0.1):
                    break
        publisher.close()
    assert received, "no JointState arrived"
    sample = received[0]
    assert str(sample.key_expr).startswith("3/fidex/so100/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_")
    assert sample.encoding == zenoh.Encoding.APPLICATION_CDR
    message = TYPESTORE.deserialize_cdr(sample.payload.to_bytes(), JOINT_STATE)
    assert (message.header.stamp.sec, message.header.stamp.nanosec) == (1_700_000_000, 500_000_000)
    assert message.name == ["elbow_flex", "gripper"]
    np.testing.assert_array_equal(message.position, [1.25, 0.5])
    sequence, stamp_ns, gid = zenoh.ext.z_deserialize(tuple[zenoh.ext.Int64, zenoh.ext.Int64, bytes],
                                                      sample.attachment)
    assert sequence >= 1 and stamp_ns > 1_600_000_000 * 10**9 and len(gid) == 16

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

from fidex.service.ros2 import (JOINT_STATE_TYPE_HASH, POSE_TYPE_HASH, JointStatePublisher,
                                encode_joint_state, encode_pose_with_covariance, object_topic, quaternion_xyzw,
                                rmw_attachment, topic_key)
from fidex.service.zenoh_args import add_zenoh_arguments, zenoh_config

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE = "geometry_msgs/msg/PoseWithCovarianceStamped"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def test_the_type_hash_is_the_one_rosbags_computes_for_jazzy():
    assert TYPESTORE.hash_rihs01(JOINT_STATE) == JOINT_STATE_TYPE_HASH
    assert TYPESTORE.hash_rihs01(POSE) == POSE_TYPE_HASH


def test_quaternions_agree_with_gtsam_on_every_branch():
    import gtsam

    rng = np.random.default_rng(4)
    turns = [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]  # each branch
    turns += [gtsam.Rot3.Expmap(rng.normal(size=3) * 2).matrix() for _ in range(50)]
    for rotation in turns:
        q = gtsam.Rot3(rotation).toQuaternion()
        expected, got = np.array([q.x(), q.y(), q.z(), q.w()]), quaternion_xyzw(rotation)
        assert got[3] >= 0 and (np.allclose(got, expected, atol=1e-12) or np.allclose(got, -expected, atol=1e-12))


def test_rosbags_decodes_an_objects_pose_and_its_covariance_in_the_base_frame():
    import gtsam

    rng = np.random.default_rng(8)
    base_T_object = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, 0.2, -0.3), np.array([0.2, -0.05, 0.0125])).matrix()
    root = rng.normal(size=(6, 6))
    covariance = root @ root.T * 1e-6  # fidex's tangent: rotation then translation, object frame
    payload = encode_pose_with_covariance(1_712_345_678.5, "base", base_T_object, covariance)
    message = TYPESTORE.deserialize_cdr(payload, POSE)
    assert (message.header.stamp.sec, message.header.stamp.nanosec, message.header.frame_id) == \
        (1_712_345_678, 500_000_000, "base")
    position, orientation = message.pose.pose.position, message.pose.pose.orientation
    assert np.allclose([position.x, position.y, position.z], base_T_object[:3, 3])
    q = gtsam.Rot3(base_T_object[:3, :3]).toQuaternion()
    assert np.allclose([orientation.x, orientation.y, orientation.z, orientation.w], [q.x(), q.y(), q.z(), q.w()])
    # Sampled perturbations of the pose, measured as ROS reads them (base-frame translation, then the
    # base-frame rotation vector), have the covariance the message gives.
    samples = rng.multivariate_normal(np.zeros(6), covariance, 20000)
    measured = []
    for xi in samples:
        moved = gtsam.Pose3(base_T_object).retract(xi).matrix()
        turn = gtsam.Rot3.Logmap(gtsam.Rot3(moved[:3, :3] @ base_T_object[:3, :3].T))
        measured.append(np.concatenate([moved[:3, 3] - base_T_object[:3, 3], turn]))
    np.testing.assert_allclose(np.array(message.pose.covariance).reshape(6, 6), np.cov(np.array(measured).T),
                               atol=0.05 * np.abs(covariance).max())
    assert bytes(TYPESTORE.serialize_cdr(message, POSE)) == payload


def test_object_topics_are_ros_names():
    assert object_topic("puck") == "/fidex/objects/puck"
    assert object_topic("cube-2.b") == "/fidex/objects/cube_2_b"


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

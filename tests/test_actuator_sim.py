"""SimArm: the simulated world behind the device interface, in the calibrated frame."""

import numpy as np
import pytest

from fidex_graph.vision.camera import CameraIntrinsics
from fidex.service.actuator.device import DeviceError
from fidex.service.actuator.safety import SafetyLimits, safe_command
from fidex.service.actuator.sim_backend import SimArm
from fidex.service.sim import ArmFaults, SceneStyle, SimWorld

SMALL_CAMERA = CameraIntrinsics.pinhole(450.0, 640, 360)


@pytest.fixture
def world(so100):
    offsets = np.radians([2.0, -1.5, 1.0, 3.0, -2.0, 20.0])
    faults = ArmFaults(np.radians(np.full(6, 0.5)), offsets)
    start = np.array([0.0, -1.5, 1.5, 0.5, 0.0, 0.3])
    with SimWorld(so100, np.random.default_rng(0), SMALL_CAMERA, np.eye(4), faults=faults,
                  style=SceneStyle.plain(), initial_angles=start) as world:
        yield world


def test_sim_arm_reads_and_commands_in_the_calibrated_frame(world):
    with SimArm(world) as arm:
        assert arm.joint_names == world.robot.model.joint_names
        assert arm.read() == world.encoder_readings()
        targets = {"shoulder_pan": 0.3, "elbow_flex": 1.2, "gripper": 0.5}
        assert arm.send(targets) == pytest.approx(targets)
        world.settle()
        readings = arm.read()
        # the servo holds its calibrated target up to its compliance under load and a tick
        for name, target in targets.items():
            assert readings[name] == pytest.approx(target, abs=np.radians(3.0))
        # true link angle = reading + offset, up to the play and the compliance
        truth = dict(zip(arm.joint_names, world.link_angles()))
        true_gripper = readings["gripper"] + world.true_offsets["gripper"]
        assert truth["gripper"] == pytest.approx(true_gripper, abs=np.radians(1.0))


def test_sim_arm_behind_the_safety_envelope(world, so100):
    limits = SafetyLimits.from_robot(so100, max_step_rad=0.05, max_velocity_rad_s=1.0)
    with SimArm(world) as arm:
        current = arm.read()
        command = safe_command({"shoulder_pan": 2.0}, current, limits, dt_s=0.1)
        assert command.sent == {"shoulder_pan": pytest.approx(current["shoulder_pan"] + 0.05)}
        assert arm.send(command.sent) == pytest.approx(command.sent)


def test_sim_arm_refuses_use_when_not_connected_and_bad_targets(world):
    arm = SimArm(world)
    with pytest.raises(DeviceError):
        arm.read()
    arm.connect()
    with pytest.raises(ValueError, match="no joints named"):
        arm.send({"Rotation": 0.0})
    with pytest.raises(ValueError, match="not finite"):
        arm.send({"gripper": float("inf")})
    arm.disconnect()
    with pytest.raises(DeviceError):
        arm.send({"gripper": 0.0})


def test_open_device_builds_a_sim_arm(world, so100):
    from fidex.service.actuator import open_device

    arm = open_device("sim", so100, world=world)
    assert isinstance(arm, SimArm) and arm.world is world

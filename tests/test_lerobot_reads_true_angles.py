"""After `fidex calibrate --write`, LeRobot 0.4.4's own SOFollower reads the arm's true angles.

A simulated SO-100 on the emulated STS3215 bus: each servo's raw count is its true angle in
LeRobot's convention (robot.toml [lerobot], URDF angle = sign * LeRobot angle + zero) in whole
encoder ticks from where its horn sits. It is calibrated as `lerobot-calibrate` does (half-turn
homing at a "middle" pose, then the motion's ends recorded), with ends a few degrees off
symmetric about LeRobot's zero, as a person's hand leaves them: LeRobot's zero is the middle of
the recorded range, so its degrees are that far off. fidex's offsets are the true ones 0.01 deg
off. `fidex calibrate --live --write` (a stand-in estimator on loopback
Zenoh) rewrites the file; LeRobot then writes it to the servos itself (SOFollower.calibrate: Enter
takes the file), reconnects with calibrate=False, and its observations, through the robot's map,
must be the true angles within 0.1 deg at random poses. Expected values come from the simulated
counts and LeRobot's published formulas, never from fidex's conversion code.

Needs lerobot (marker `lerobot`, run by `.ci/run 4`).
"""

import io
import math

import numpy as np
import pytest
import zenoh

from fidex.service import protocol
from fidex.service.actuator.lerobot_calibration import MotorCalibration, save_calibration
from fidex.service.protocol import OffsetsMessage
from fidex.tools import cli
from fidex_graph.model.robots import load_robot
from servo_bus_emulator import GOAL_POSITION, HOMING_OFFSET, MAX_LIMIT, MIN_LIMIT, EmulatedServo, ServoBusEmulator
from zenoh_helpers import config, free_endpoint

pytestmark = pytest.mark.lerobot
ROBOT_ID = "simulated_arm"
ENCODER_TICK_RAD = 2 * math.pi / 4096  # the encoder's own tick; LeRobot's degrees take 4095 a turn
FIDEX_ERROR_RAD = math.radians(0.01)  # fidex's offsets: the true ones this far off
TOLERANCE_DEG = 0.1
FULL_TURN = "wrist_roll"  # LeRobot records no range for it: 0..4095, its zero where the arm was homed
# Each joint's motion in LeRobot's angle (rad) before the person's error: symmetric about LeRobot's
# zero for the arm joints; the jaw's from closed (-0.1) to open (1.7), its middle far from zero.
# What stays after the write: LeRobot's zero placed to a quarter tick (half on the full turn), the
# encoder's half tick, LeRobot's 4095 ticks a turn (|angle| / 4095 rad: 0.02 deg at 1.5 rad, 0.035
# at wrist_roll's 2.5, where the worst pose measured 0.11 deg) and fidex's 0.01 deg.
MOTION_RAD = {"shoulder_pan": (-1.5, 1.5), "shoulder_lift": (-1.5, 1.5), "elbow_flex": (-1.5, 1.5),
              "wrist_flex": (-1.5, 1.5), "wrist_roll": (-1.5, 1.5), "gripper": (-0.1, 1.7)}
MISCALIBRATION_RAD = math.radians(5.0)  # how far off symmetric the recorded ends are (at most)


def fidex_calibrate(*argv):
    args = cli.build_parser("calibrate").parse_args(["calibrate", *argv])
    return args.run(args)


class SimulatedArm:
    """Six servos: raw count = horn + LeRobot angle / tick, rounded (the encoder is whole ticks)."""

    def __init__(self, robot, rng):
        self.robot, self.map = robot, robot.facts.lerobot_map
        self.horn = {name: 2048 + rng.integers(-300, 300) + rng.uniform(-0.5, 0.5) for name in self.map}
        self.error = {name: rng.uniform(-1, 1) * MISCALIBRATION_RAD for name in self.map}
        self.motion = {name: (low + self.error[name], high + self.error[name]) for name, (low, high) in MOTION_RAD.items()}

    def count(self, name, urdf_rad):
        return round(self.horn[name] + self.map[name].lerobot_rad(urdf_rad) / ENCODER_TICK_RAD)

    def urdf(self, name, lerobot_rad):
        return self.map[name].urdf_rad(lerobot_rad)

    def lerobot_calibration(self):
        """What lerobot-calibrate records: homing at the motion's middle as the person holds it (for
        the full turn that is where its zero lands), then the present ticks at the motion's ends."""
        out = {}
        for name, (low, high) in self.motion.items():
            homing = self.count(name, self.urdf(name, (low + high) / 2)) - 2047
            ends = sorted(self.count(name, self.urdf(name, end)) - homing for end in (low, high))
            ends = (0, 4095) if name == FULL_TURN else ends
            out[name] = MotorCalibration(self.robot.facts.motor_ids[name], 0, homing, *ends)
        return out

    def random_pose(self, rng):
        """True URDF angles inside the recorded motion (LeRobot clamps the gripper's percent to it)."""
        return {name: self.urdf(name, rng.uniform(low + 0.05, high - 0.05)) for name, (low, high) in self.motion.items()}


def lerobot_reading_rad(count, motor):
    """LeRobot's angle (rad) of a raw count under a file entry, by its own formulas: present = count - H,
    degrees (present - mid) * 360 / 4095."""
    return (count - motor.homing_offset - (motor.range_min + motor.range_max) / 2) * 2 * math.pi / 4095


def observed_urdf(observation, calibration, robot):
    """LeRobot's observation in URDF angles through the robot's map: degrees for the arm joints; the
    gripper's percent turned back into its present position as LeRobot's range mode defines it
    (percent = (present - min) / (max - min) * 100, reversed with drive_mode), then the same formula."""
    out = {}
    for name, joint in robot.facts.lerobot_map.items():
        value, motor = observation[f"{name}.pos"], calibration[name]
        if name == "gripper":
            percent = 100 - value if motor.drive_mode else value
            present = motor.range_min + percent / 100 * (motor.range_max - motor.range_min)
            value = math.degrees((present - (motor.range_min + motor.range_max) / 2) * 2 * math.pi / 4095)
        out[name] = joint.urdf_rad(math.radians(value))
    return out


def so_follower(port, calibration_dir):
    from lerobot.robots.so_follower import SOFollower, SOFollowerRobotConfig

    return SOFollower(SOFollowerRobotConfig(port=port, id=ROBOT_ID, calibration_dir=calibration_dir,
                                            use_degrees=True))


def errors_deg(robot, port, calibration_dir, arm, poses, bus):
    """Per pose, per joint: LeRobot's reading through the map minus the true angle (deg)."""
    lerobot = so_follower(port, calibration_dir)
    lerobot.connect(calibrate=False)
    try:
        assert lerobot.is_calibrated  # the servos hold the file: LeRobot reads through it
        out = []
        for pose in poses:
            with bus.lock:  # the arm is put there; torque holds it at the goal
                for name, angle in pose.items():
                    servo = bus.servos[robot.facts.motor_ids[name]]
                    servo.actual = arm.count(name, angle)
                    servo.set_register(GOAL_POSITION, servo.present)
            seen = observed_urdf(lerobot.get_observation(), lerobot.calibration, robot)
            out.append({name: math.degrees(seen[name] - pose[name]) for name in pose})
        return out
    finally:
        lerobot.disconnect()


@pytest.fixture(params=["so100", "so100 with wrist_flex and gripper servos reversed"])
def robot(request, tmp_path):
    so100 = load_robot("so100")
    if request.param == "so100":
        return so100
    folder = tmp_path / "so100"  # the robot's name is its folder's: the stand-in estimator answers so100
    folder.mkdir()
    for name in ("so100.urdf", "exoskeleton.toml"):
        (folder / name).write_text((so100.folder / name).read_text())
    toml = (so100.folder / "robot.toml").read_text()
    for name in ("wrist_flex", "gripper"):
        toml = toml.replace(f"{name} = {{sign = 1,", f"{name} = {{sign = -1,")
    (folder / "robot.toml").write_text(toml)
    reversed_robot = load_robot(str(folder))
    assert reversed_robot.facts.lerobot_map["gripper"].sign == -1
    return reversed_robot


def test_lerobot_reads_true_angles_after_fidex_writes_its_calibration(robot, tmp_path, monkeypatch):
    rng = np.random.default_rng(17)
    arm = SimulatedArm(robot, rng)
    before = arm.lerobot_calibration()
    calibration_dir = tmp_path / "calibration"
    path = calibration_dir / f"{ROBOT_ID}.json"
    save_calibration(before, path)
    poses = [arm.random_pose(rng) for _ in range(20)]
    start = arm.random_pose(rng)  # the pose the estimator calibrated at
    servos = [EmulatedServo(motor.id, actual=arm.count(name, start[name])) for name, motor in before.items()]
    for servo, motor in zip(servos, before.values()):
        for address, value in ((HOMING_OFFSET, motor.homing_offset), (MIN_LIMIT, motor.range_min),
                               (MAX_LIMIT, motor.range_max)):
            servo.set_register(address, value)
        servo.power_on()

    # fidex's offsets: the calibration's own (true angle - reading through the map, where LeRobot's
    # convention reads 0, the count not yet rounded to a tick), each 0.01 deg off one way or the other
    offsets = {name: arm.urdf(name, 0.0) - arm.urdf(name, lerobot_reading_rad(arm.horn[name], motor))
               + rng.choice((-1, 1)) * FIDEX_ERROR_RAD for name, motor in before.items()}
    sigmas = dict.fromkeys(offsets, FIDEX_ERROR_RAD)
    endpoint = free_endpoint()
    reply = OffsetsMessage("so100", 0.0, 0, offsets, sigmas, 1, observed_joints=list(offsets)).to_json()
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    with zenoh.open(config("-l", endpoint)) as session, session.declare_queryable(
            protocol.calibrate_key("so100"), lambda query: query.reply(protocol.calibrate_key("so100"), reply),
            complete=True):
        assert fidex_calibrate("--live", "-e", endpoint, "--robot", str(robot.folder), "--write", str(path),
                               "--yes") == 0
    assert path.with_name(path.name + ".bak").exists()

    with ServoBusEmulator(servos) as bus:
        # before: the servos hold LeRobot's own calibration, kept as the .bak
        old_dir = tmp_path / "old"
        old_dir.mkdir()
        (old_dir / path.name).write_text(path.with_name(path.name + ".bak").read_text())
        worst_before = np.abs([list(e.values()) for e in errors_deg(robot, bus.port, old_dir, arm, poses, bus)]).max()
        assert worst_before > 1.0  # the person's few degrees, and the jaw's half motion
        # LeRobot puts the new file into the servos itself: they hold another calibration, so
        # connect(calibrate=True) asks, and Enter takes the file
        asked = []
        monkeypatch.setattr("builtins.input", lambda prompt="": asked.append(prompt) or "")
        lerobot = so_follower(bus.port, calibration_dir)
        lerobot.connect(calibrate=True)
        lerobot.disconnect()
        assert len(asked) == 1 and "calibration file" in asked[0]
        errors = errors_deg(robot, bus.port, calibration_dir, arm, poses, bus)
    worst = {name: max(abs(e[name]) for e in errors) for name in errors[0]}
    print(f"LeRobot's angles through the map minus the truth, worst of {len(poses)} poses (deg): before "
          f"{worst_before:.3f}, after", {name: round(value, 4) for name, value in worst.items()})
    assert max(worst.values()) < TOLERANCE_DEG, worst
    written = lerobot.calibration
    for name, joint in robot.facts.lerobot_map.items():
        assert written[name].drive_mode == (1 if joint.sign < 0 else 0), name

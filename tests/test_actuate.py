"""The actuator process on loopback Zenoh: the service's session and a client session, peers on
127.0.0.1 with a fresh port each test and multicast scouting off. A recording fake arm checks what
reaches the device; the sim backend (small camera, never rendered) checks that commands move it."""

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Mapping

import numpy as np
import pytest
import zenoh

from fidex.service import protocol
from fidex.service.actuator import ArmDevice, SafetyLimits, open_device
from fidex.service.actuator.device import checked_targets
from fidex.service.actuator_service import ActuatorService, ActuatorSettings
from fidex.service.protocol import CommandMessage, EncoderMessage, OffsetsMessage
from zenoh_helpers import REPO, Inbox, config, free_endpoint, validate
from fidex.tools.actuate_command import SIM_IMAGE_SIZE

pytestmark = pytest.mark.integration

TIMEOUT_S = 10.0


class RecordingArm(ArmDevice):
    """Reads fixed positions (rad); records every send, and moves its reading there."""

    def __init__(self, joint_names, positions):
        self.joint_names = tuple(joint_names)
        self.positions = dict(positions)
        self.sent: list[dict[str, float]] = []

    def connect(self):
        pass

    def read(self):
        return dict(self.positions)

    def send(self, targets: Mapping[str, float]):
        targets = checked_targets(targets, self.joint_names)
        self.sent.append(targets)
        self.positions.update(targets)
        return targets

    def disconnect(self):
        pass


@pytest.fixture
def limits(so100):
    return SafetyLimits.from_robot(so100, estimate_stale_after_s=float("inf"))


def middle(so100):
    return dict(zip(so100.model.joint_names, ((so100.model.lower + so100.model.upper) / 2).tolist()))


class Running:
    """ActuatorService.run in a thread, for the length of a `with`."""

    def __init__(self, service):
        self.service, self.stop = service, threading.Event()
        self.thread = threading.Thread(target=service.run, args=(self.stop,))

    def __enter__(self):
        self.thread.start()
        return self.service

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(TIMEOUT_S)


def commander(session):
    publisher = session.declare_publisher(protocol.command_key("so100"), encoding=protocol.encoding(CommandMessage))
    seq = iter(range(10**9))

    def send(targets, robot="so100"):
        # json.dumps rather than to_json, which refuses NaN: a broken sender may not.
        publisher.put(json.dumps({"schema": CommandMessage.SCHEMA, "robot": robot, "stamp": time.time(),
                                  "seq": next(seq), "frame": "calibrated", "targets": targets}))
    return send


def wait_until(condition, timeout=TIMEOUT_S):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.01)
    return False


def test_encoders_are_published_on_the_settings_schedule_with_a_valid_schema(so100, limits, peers):
    service_side, client_side = peers
    inbox = Inbox()
    arm = RecordingArm(so100.model.joint_names, middle(so100))
    with client_side.declare_subscriber(protocol.encoders_key("so100"), inbox), \
            ActuatorService(service_side, so100, arm, limits) as service, Running(service):
        samples = inbox.wait_for(150)
    readings = [validate(s, EncoderMessage) for s in samples[-100:]]
    assert all(r.positions == middle(so100) and r.robot == "so100" for r in readings)
    assert [r.seq for r in readings] == list(range(readings[0].seq, readings[0].seq + 100))
    # The schedule, not this machine's speed: the rate is at least 50 Hz, each reading is stamped when
    # read, and the loop never runs ahead of its period (after a stall it catches up by one step, so 100
    # readings span at least 97 periods; a stamp may lag its step by a little: one period more).
    rate_hz = service.settings.rate_hz
    assert rate_hz >= 50.0
    stamps = np.array([r.stamp for r in readings])
    assert np.all(np.diff(stamps) > 0)
    assert stamps[-1] - stamps[0] >= 96 / rate_hz, (stamps[-1] - stamps[0]) * rate_hz


def test_a_command_moves_the_simulated_arm_in_bounded_steps(so100, limits, peers):
    from fidex_graph.synthetic.scenes import scene_camera
    from fidex.service.sim import sample_world_at_scale

    service_side, client_side = peers
    send = commander(client_side)
    with sample_world_at_scale(so100, np.random.default_rng(0), scene_camera(*SIM_IMAGE_SIZE)) as world, \
            open_device("sim", so100, world=world) as arm:
        start = arm.read()
        target = {"elbow_flex": start["elbow_flex"] + 0.4, "wrist_flex": start["wrist_flex"] - 0.3}
        sent = []
        real_send = arm.send
        arm.send = lambda targets: sent.append((arm.read(), dict(targets))) or real_send(targets)
        with ActuatorService(service_side, so100, arm, limits, physics=world.step) as service, Running(service):
            time.sleep(0.3)  # the command subscription reaches the client
            for _ in range(60):
                send(target)
                time.sleep(0.05)
            assert wait_until(lambda: all(abs(arm.read()[n] - v) < 0.03 for n, v in target.items()), 3.0), \
                (arm.read(), target)
    moves = [(reading, targets) for reading, targets in sent if set(targets) == set(target)]
    assert len(moves) > 10
    for reading, targets in moves:  # every command within one step of the reading it was bounded against
        assert all(abs(v - reading[n]) <= limits.max_step_rad + 0.01 for n, v in targets.items())


@pytest.mark.parametrize("targets, robot", [
    ({"elbow_flex": float("nan")}, "so100"),
    ({"elbow_flex": 0.1, "shoulder_pan": float("inf")}, "so100"),
    ({"elbow_flex": 0.1, "tail": 0.2}, "so100"),
    ({"elbow_flex": 0.1}, "other_robot"),
])
def test_bad_commands_never_reach_the_device(so100, limits, peers, caplog, targets, robot):
    service_side, client_side = peers
    arm = RecordingArm(so100.model.joint_names, middle(so100))
    send = commander(client_side)
    with ActuatorService(service_side, so100, arm, limits):
        assert wait_until(lambda: send({"elbow_flex": middle(so100)["elbow_flex"] + 0.01}) or arm.sent)
        time.sleep(0.2)  # the probes still in flight
        good = len(arm.sent)
        with caplog.at_level("WARNING", logger="fidex.service.actuator_service"):
            send(targets, robot)
            assert wait_until(lambda: any("rejected command" in r.message for r in caplog.records))
        assert len(arm.sent) == good
        assert len([r for r in caplog.records if "rejected command" in r.message]) == 1


def test_out_of_limit_targets_are_clamped_to_the_limits(so100, limits, peers):
    service_side, client_side = peers
    upper = so100.model.upper[so100.model.joint_index("elbow_flex")]
    arm = RecordingArm(so100.model.joint_names, {**middle(so100), "elbow_flex": float(upper) - 0.01})
    send = commander(client_side)
    with ActuatorService(service_side, so100, arm, limits):
        assert wait_until(lambda: send({"elbow_flex": 50.0}) or arm.sent)
    assert arm.sent[0] == {"elbow_flex": pytest.approx(upper)}


def test_stale_commands_hold_the_position(so100, peers, caplog):
    service_side, client_side = peers
    limits = SafetyLimits.from_robot(so100, command_stale_after_s=0.2, estimate_stale_after_s=float("inf"))
    arm = RecordingArm(so100.model.joint_names, middle(so100))
    send = commander(client_side)
    with caplog.at_level("WARNING", logger="fidex.service.actuator_service"), \
            ActuatorService(service_side, so100, arm, limits) as service, Running(service):
        assert wait_until(lambda: send({"elbow_flex": middle(so100)["elbow_flex"] + 0.1}) or arm.sent)
        assert wait_until(lambda: len(arm.sent[-1]) == len(so100.model.joint_names))
        time.sleep(0.5)
        held = [sent for sent in arm.sent if len(sent) > 1]
    assert held == [arm.read()]  # the reading, once, not at every step
    assert any("holding position" in r.message and "command" in r.message for r in caplog.records)


class LoadedArm(RecordingArm):
    """A servo under load: its reading rests SAG_RAD short of (below) each target."""

    SAG_RAD = 0.03

    def send(self, targets: Mapping[str, float]):
        targets = checked_targets(targets, self.joint_names)
        self.sent.append(targets)
        self.positions.update({name: value - self.SAG_RAD for name, value in targets.items()})
        return targets


def test_a_hold_keeps_the_targets_so_a_loaded_arm_does_not_sag(so100, peers):
    """Sending the reading as the hold's target would move a loaded joint down by its sag once more."""
    service_side, client_side = peers
    limits = SafetyLimits.from_robot(so100, command_stale_after_s=0.2, estimate_stale_after_s=float("inf"))
    start = middle(so100)
    arm = LoadedArm(so100.model.joint_names, start)
    send = commander(client_side)
    with ActuatorService(service_side, so100, arm, limits) as service, Running(service):
        assert wait_until(lambda: send({"elbow_flex": start["elbow_flex"] + 0.05}) or arm.sent)
        assert wait_until(lambda: len(arm.sent[-1]) == len(so100.model.joint_names))  # commands stopped: the hold
        time.sleep(0.3)
    commanded = [sent for sent in arm.sent if len(sent) == 1][-1]  # the last step toward the goal that passed
    held = [sent for sent in arm.sent if len(sent) > 1]
    assert commanded["elbow_flex"] > start["elbow_flex"] + LoadedArm.SAG_RAD / 2  # the arm did move up
    assert held[0] == {**start, **commanded}
    assert arm.read()["elbow_flex"] == pytest.approx(commanded["elbow_flex"] - LoadedArm.SAG_RAD)  # where it was left


def test_commands_wait_for_the_estimators_liveliness_token(so100, peers):
    service_side, client_side = peers
    limits = SafetyLimits.from_robot(so100)
    arm = RecordingArm(so100.model.joint_names, middle(so100))
    send = commander(client_side)
    target = {"elbow_flex": middle(so100)["elbow_flex"] + 0.05}
    with ActuatorService(service_side, so100, arm, limits, ActuatorSettings()):
        assert not wait_until(lambda: send(target) or arm.sent, 1.0)
        token = client_side.liveliness().declare_token(protocol.estimator_alive_key("so100"))
        assert wait_until(lambda: send(target) or arm.sent)
        token.undeclare()


def test_offsets_place_the_limits_but_leave_readings_and_targets_alone(so100, limits, peers):
    service_side, client_side = peers
    lower = limits.lower["gripper"]
    arm = RecordingArm(so100.model.joint_names, {**middle(so100), "gripper": lower + 0.01})
    publisher = client_side.declare_publisher(protocol.offsets_key("so100"), encoding=protocol.encoding(OffsetsMessage))
    send, inbox = commander(client_side), Inbox()
    offsets = {"gripper": 0.8, "shoulder_pan": 2.0}  # the jaw homed 0.8 rad off; the pan's is refused
    with client_side.declare_subscriber(protocol.encoders_key("so100"), inbox), \
            ActuatorService(service_side, so100, arm, limits) as service, Running(service):
        def reaches(target, expected):  # the arm follows each sent target, so resending walks it there
            return wait_until(lambda: send({"gripper": target})
                              or (arm.sent and arm.sent[-1]["gripper"] == pytest.approx(expected)))

        # Below the URDF's bound as a reading, inside it as a true angle once the offset is known.
        assert reaches(lower - 0.05, lower)  # no offsets yet: the bound itself
        assert wait_until(lambda: publisher.put(OffsetsMessage("so100", 0.0, 0, offsets, {}, 1).to_json())
                          or service.offsets)
        assert service.offsets == {"gripper": 0.8}
        assert reaches(lower - 0.05, lower - 0.05)  # true: lower + 0.75
        assert reaches(limits.upper["gripper"], limits.upper["gripper"] - 0.8)  # true: the upper bound itself
        time.sleep(0.1)
        reading = validate(inbox.samples[-1], EncoderMessage)
    assert reading.positions == arm.positions  # raw readings: the estimator applies the offsets


def test_an_actuator_started_late_asks_the_estimator_for_its_offsets(so100, limits, peers):
    service_side, client_side = peers
    offsets = OffsetsMessage("so100", 0.0, 3, {"elbow_flex": 0.05}, {"elbow_flex": 0.01}, 1)
    answer = client_side.declare_queryable(protocol.calibrate_key("so100"),
                                           lambda query: query.reply(query.key_expr, offsets.to_json()))
    token = client_side.liveliness().declare_token(protocol.estimator_alive_key("so100"))
    try:
        with ActuatorService(service_side, so100, RecordingArm(so100.model.joint_names, middle(so100)),
                             limits) as service:
            assert wait_until(lambda: service.offsets == {"elbow_flex": 0.05})
    finally:
        token.undeclare()
        answer.undeclare()


def test_the_liveliness_token_is_held_while_running(so100, limits, peers):
    service_side, client_side = peers
    arm = RecordingArm(so100.model.joint_names, middle(so100))

    def alive():
        return [str(r.ok.key_expr) for r in client_side.liveliness().get(protocol.alive_pattern("so100"),
                                                                          timeout=2.0) if r.ok]
    with ActuatorService(service_side, so100, arm, limits):
        assert wait_until(lambda: alive() == [protocol.actuator_alive_key("so100")])
    assert wait_until(lambda: alive() == [])
    assert arm.sent[-1] == arm.read()  # closing held the position


def test_fidex_actuate_sim_publishes_and_stops_cleanly_on_sigterm():
    endpoint = free_endpoint()
    with zenoh.open(config("-l", endpoint)) as session:
        encoders, alive = Inbox(), Inbox()
        with session.declare_subscriber(protocol.encoders_key("so100"), encoders), \
                session.liveliness().declare_subscriber(protocol.alive_pattern("so100"), alive):
            process = subprocess.Popen(
                [sys.executable, "-m", "fidex.tools.cli", "actuate", "--backend", "sim", "--no-estimator", "-e", endpoint],
                cwd=REPO, env={**os.environ, "MUJOCO_GL": "egl"}, stderr=subprocess.PIPE, text=True)
            try:
                assert encoders.wait_for(10, timeout=60), "fidex actuate published no readings"
                validate(encoders.samples[-1], EncoderMessage)
                process.send_signal(signal.SIGTERM)
                assert process.wait(timeout=20) == 0, process.stderr.read()
                assert [s.kind for s in alive.wait_for(2)][-1] == zenoh.SampleKind.DELETE
            finally:
                if process.poll() is None:
                    process.kill()
                    process.wait()

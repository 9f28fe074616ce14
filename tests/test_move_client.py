"""The control loop over real Zenoh sessions, against a stand-in actuator and estimator on loopback."""

import logging
import math
import threading
import time

import numpy as np
import pytest
import zenoh

from fidex.service import protocol
from fidex.service.actuator.safety import SafetyLimits, Watchdog, safe_command
from fidex.service.control import move
from fidex.service.move_client import (MoveError, StateWatch, ZenohArm, estimator_calibration, ramp_toward,
                                       wait_for_object)
from fidex.service.protocol import CommandMessage, EncoderMessage, ObjectMessage, OffsetsMessage, StateMessage

pytestmark = pytest.mark.integration

JOINTS = ("shoulder_pan", "elbow_flex")
TRUE_OFFSETS = {"shoulder_pan": 0.05, "elbow_flex": -0.04}
SAG = 0.03  # the arm stops this fraction of its command short (gravity): what refinement removes


class FakeServices:
    """An actuator (readings out at 50 Hz) inside the real actuator's envelope, and an estimator
    (true angles out at 20 Hz).

    As fidex.service.actuator_service does: each command goes through safe_command against the present
    reading, with dt the time since the previous command sent (command_stale_after_s after a hold),
    and the watchdog makes the arm hold its reading once commands stop.
    """

    def __init__(self, session: zenoh.Session, limits: SafetyLimits):
        self.target = {name: 0.0 for name in JOINTS}  # what the servos were last sent (rad, command frame)
        self.true = {name: TRUE_OFFSETS[name] for name in JOINTS}
        self.reading = {name: 0.0 for name in JOINTS}
        self.arrivals: list[float] = []  # monotonic arrival time of every command
        self.commands: list[CommandMessage] = []  # every command, as it arrived
        self.rejected: list[str] = []
        self.holds = 0  # changes to holding after the first command
        self.stop = threading.Event()
        self._limits = limits
        self._watchdog = Watchdog(limits.command_stale_after_s, math.inf)
        self._holding, self._last_sent = True, None
        self._lock = threading.Lock()
        self._session = session
        self._commands = session.declare_subscriber(protocol.command_key("so100"), self._on_command)
        self._offsets = session.declare_queryable(protocol.calibrate_key("so100"), self._on_calibrate)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _on_command(self, sample):
        command = CommandMessage.from_json(sample.payload.to_bytes())
        targets = command.targets
        with self._lock:
            now = time.monotonic()
            self.arrivals.append(now)
            self.commands.append(command)
            self._watchdog.command_received(now)
            dt = self._limits.command_stale_after_s if self._last_sent is None else now - self._last_sent
            safe = safe_command(targets, self.reading, self._limits, max(dt, 1e-9))
            if safe.rejected:
                self.rejected.extend(safe.rejected)
                return
            self.target.update(safe.sent)
            self._holding, self._last_sent = False, now

    def _on_calibrate(self, query):
        # The estimator's offsets are a little off, as one image's are.
        offsets = {name: value + 0.01 for name, value in TRUE_OFFSETS.items()}
        message = OffsetsMessage("so100", time.time(), 0, offsets, {name: 0.01 for name in JOINTS}, 1)
        query.reply(protocol.calibrate_key("so100"), message.to_json())

    def _run(self):
        seq = 0
        while not self.stop.wait(0.02):
            with self._lock:
                for name in JOINTS:  # a first-order approach to where the sagging arm comes to rest
                    rest = self.target[name] * (1 - SAG) + TRUE_OFFSETS[name]
                    self.true[name] += 0.5 * (rest - self.true[name])
                self.reading = {name: self.true[name] - TRUE_OFFSETS[name] for name in JOINTS}
                if self._watchdog.should_hold(time.monotonic()) and not self._holding:
                    self.target = dict(self.reading)  # and the arm sags from there
                    self._holding, self._last_sent = True, None
                    self.holds += 1
                readings, true = dict(self.reading), dict(self.true)
            self._session.put(protocol.encoders_key("so100"), EncoderMessage("so100", time.time(), seq,
                                                                              readings).to_json())
            if seq % 2 == 0:
                state = StateMessage("so100", time.time(), seq, 1.0, "ok", [], true,
                                     {name: 0.001 for name in JOINTS}, np.eye(4), {})
                self._session.put(protocol.state_key("so100"), state.to_json())
            seq += 1

    def close(self):
        self.stop.set()
        self._thread.join(timeout=2)
        self._commands.undeclare()
        self._offsets.undeclare()


@pytest.fixture
def limits(so100):
    return SafetyLimits.from_robot(so100)


def test_ramp_toward_steps_by_at_most_max_step_and_lands_on_the_goal():
    stepped = ramp_toward({"a": 0.0, "b": 1.0, "c": 0.5}, {"a": 0.25, "b": 0.9}, 0.125)
    assert stepped == {"a": 0.125, "b": 0.9, "c": 0.5}  # b was within reach; c has no goal
    for start, goal in ((0.0, 0.6), (0.3, -0.45)):
        setpoints = [{"j": start}]
        while setpoints[-1]["j"] != goal and len(setpoints) < 100:
            setpoints.append(ramp_toward(setpoints[-1], {"j": goal}, 0.025))
        path = [s["j"] for s in setpoints]
        assert path[-1] == goal and len(path) - 1 == math.ceil(abs(goal - start) / 0.025 - 1e-9)
        assert all(abs(b - a) <= 0.025 + 1e-12 for a, b in zip(path, path[1:]))
        assert all(min(start, goal) <= p <= max(start, goal) for p in path)  # never beyond the goal
    assert ramp_toward({"j": 0.6}, {"j": 0.6}, 0.025) == {"j": 0.6}
    with pytest.raises(ValueError):
        ramp_toward({"j": 0.0}, {"j": 1.0}, 0.0)


def test_the_loop_reaches_a_far_target_through_the_envelope(peers, limits):
    services_side, client_side = peers
    fake = FakeServices(services_side, limits)
    arm, watch = ZenohArm(client_side, "so100", timeout_s=5.0), StateWatch(client_side, "so100")
    target = {"shoulder_pan": 0.6, "elbow_flex": 1.2}  # 4 and 8 of the actuator's biggest steps away
    try:
        offsets = estimator_calibration(client_side, "so100").offsets
        result = move(arm, watch.capture, watch.estimate, target, offsets, tolerance_rad=np.radians(0.2),
                      max_corrections=4)
    finally:
        arm.close()
        watch.close()
        fake.close()
    errors = result.max_errors_rad
    assert errors[0] > np.radians(0.2)  # the offsets' error and the sag leave the first move off
    assert result.converged and errors[-1] < np.radians(0.2)
    assert len(result.steps) >= 2
    assert fake.holds == 0 and not fake.rejected


def test_the_stream_keeps_the_watchdog_from_holding_and_stops_on_close(peers, limits):
    services_side, client_side = peers
    fake = FakeServices(services_side, limits)
    arm = ZenohArm(client_side, "so100", rate_hz=20.0, speed_rad_s=1.0)
    try:
        assert arm.command({"shoulder_pan": 0.5}) == {"shoulder_pan": 0.5}
        assert arm.settle()
        ramped = len(fake.arrivals)
        assert ramped >= 10  # 0.5 rad at 1 rad/s is half a second of ticks at 20 Hz
        time.sleep(2 * limits.command_stale_after_s)
        # Idle at the goal, the stream goes on (the watchdog never held), in order, the goal in every
        # command, and never two commands sooner than a period apart (the actuator bounds each step by
        # the time since the one before: a quick second command would be clamped back).
        kept = fake.commands[ramped:]
        assert len(kept) >= 3 and fake.holds == 0 and not fake.rejected
        assert all(c.targets == {"shoulder_pan": 0.5} for c in kept)
        assert all(b.seq > a.seq for a, b in zip(fake.commands, fake.commands[1:]))
        gaps = np.diff([c.stamp for c in fake.commands])
        assert gaps.min() >= 0.9 / 20.0, gaps.min()
        assert fake.reading["shoulder_pan"] == pytest.approx(0.5 * (1 - SAG), abs=1e-3)  # held up, no sag
        assert fake.reading["elbow_flex"] == pytest.approx(0.0, abs=1e-3)  # never commanded
    finally:
        arm.close()
    time.sleep(0.05)  # let the last one in flight land
    closed = len(fake.arrivals)
    time.sleep(0.2)
    fake.close()
    assert len(fake.arrivals) == closed


def test_settle_waits_for_the_ramp_to_reach_the_goal(peers, limits):
    services_side, client_side = peers
    fake = FakeServices(services_side, limits)
    arm = ZenohArm(client_side, "so100", rest_tolerance_rad=10.0, speed_rad_s=1.0)  # any readings are at rest
    try:
        started = time.monotonic()
        arm.command({"shoulder_pan": 0.5})
        assert arm.settle()
        assert time.monotonic() - started >= 0.5  # 0.5 rad at 1 rad/s
        assert fake.target["shoulder_pan"] == 0.5  # the goal itself went out, inside the envelope
    finally:
        arm.close()
        fake.close()


def test_command_waits_for_the_first_reading_and_says_so_when_none_comes(peers, limits):
    services_side, client_side = peers
    arm = ZenohArm(client_side, "so100", timeout_s=0.3)
    try:
        started = time.monotonic()
        with pytest.raises(MoveError, match="no encoder readings") as raised:
            arm.command({"elbow_flex": 1.0})
        assert time.monotonic() - started >= 0.3 and "\n" not in str(raised.value)
    finally:
        arm.close()
    arm = ZenohArm(client_side, "so100", timeout_s=2.0)
    fakes = []
    timer = threading.Timer(0.2, lambda: fakes.append(FakeServices(services_side, limits)))
    timer.start()
    try:
        assert arm.command({"elbow_flex": 0.2}) == {"elbow_flex": 0.2}  # waited for the readings
        assert arm.settle()
        assert fakes[0].reading["elbow_flex"] == pytest.approx(0.2 * (1 - SAG), abs=1e-3)
    finally:
        timer.join()
        arm.close()
        fakes[0].close()


class _FlakyPublisher:
    """A publisher whose first `failures` puts raise."""

    def __init__(self, publisher, failures: int):
        self._publisher, self.failures = publisher, failures

    def put(self, payload):
        if self.failures > 0:
            self.failures -= 1
            raise zenoh.ZError("link down")
        self._publisher.put(payload)

    def undeclare(self):
        self._publisher.undeclare()


def test_a_failing_publish_is_logged_and_the_stream_goes_on(peers, limits, caplog):
    services_side, client_side = peers
    fake = FakeServices(services_side, limits)
    arm = ZenohArm(client_side, "so100", speed_rad_s=1.0)
    arm._publisher = _FlakyPublisher(arm._publisher, failures=3)
    try:
        with caplog.at_level(logging.INFO, logger="fidex.service.move_client"):
            arm.command({"shoulder_pan": 0.3})
            assert arm.settle()
    finally:
        arm.close()
        fake.close()
    errors = [record for record in caplog.records if record.levelno == logging.ERROR]
    assert len(errors) == 1 and "link down" in caplog.text  # once per outage, not once per tick
    assert fake.reading["shoulder_pan"] == pytest.approx(0.3 * (1 - SAG), abs=1e-3)


def test_fidex_move_reports_bad_targets_and_absent_services_in_one_line(capsys):
    from fidex.tools.cli import main
    for argv, message in ((["{not json"], "not JSON"), (['{"tail": 1}'], "unknown joints"),
                          (['{"elbow_flex": 1}', "-e", "tcp/127.0.0.1:1", "--timeout", "0.5"], "no ")):
        code = main(["move", *argv])
        err = capsys.readouterr().err
        assert code in (1, 2) and message in err and err.count("\n") == 1 and "Traceback" not in err


def _puck_seen(seq: int, sigma_m: float) -> ObjectMessage:
    return ObjectMessage("so100", "puck", 1.7e9 + seq, seq, np.eye(4), [0.01] * 3, [sigma_m, sigma_m / 2, sigma_m], 2)


@pytest.mark.parametrize("sigmas_mm, settled_mm, expect_seq", [
    ((12.0, 6.0, 2.0, 1.0), 2.5, 2),  # the first pose within the bound, not the first pose
    ((12.0, 4.0, 6.0), 2.5, 1),  # none settles before the timeout: the most certain that came
    ((12.0, 6.0), None, 0),  # no bound: the first
])
def test_wait_for_object_waits_for_a_settled_pose(peers, sigmas_mm, settled_mm, expect_seq):
    service_side, client_side = peers
    publisher = service_side.declare_publisher(protocol.object_key("so100", "puck"))

    def publish():
        time.sleep(0.3)  # after the subscriber is declared
        for seq, sigma_mm in enumerate(sigmas_mm):
            publisher.put(_puck_seen(seq, sigma_mm / 1000).to_json())
            time.sleep(0.05)

    publishing = threading.Thread(target=publish, daemon=True)
    publishing.start()
    settled = None if settled_mm is None else settled_mm / 1000
    seen = wait_for_object(client_side, "so100", "puck", timeout_s=1.5, settled_m=settled)
    publishing.join()  # before the sessions close
    assert seen is not None and seen.seq == expect_seq

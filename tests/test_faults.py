"""Faults injected into the whole system while the arm moves (scripts.fault_drills): each process of
the demo SIGKILLed and started again, a frozen subscriber, garbage and stale camera frames. The
others keep running, the actuator holds when its commander or estimator goes silent, and every
flow comes back. Deadlines are generous; scripts/soak.py measures how long recoveries take."""

import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from fidex.service import protocol
from fidex.service.actuator.safety import SafetyLimits
from fidex.service.protocol import ImageHeader
from scripts.fault_drills import Deployment

pytestmark = pytest.mark.integration

STARTUP_S = 120.0  # a service's start on two busy cores, MuJoCo and gtsam imports included
QUIET_S = 1.0  # a stream counts as stopped after this long without a sample
HOLD = SafetyLimits.command_stale_after_s, SafetyLimits.estimate_stale_after_s


def wait_flowing(deployment, stream, after, timeout=STARTUP_S):
    arrived = deployment.wait_for(stream, after, timeout)
    assert arrived is not None, f"no {stream} within {timeout:g} s after t={after:.1f}"
    return arrived


def wait_quiet(deployment, stream, timeout):
    """The time the stream's last sample arrived, once it has been quiet for QUIET_S."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        times = deployment.recorder[stream].times
        if times and time.monotonic() - times[-1] > QUIET_S:
            return times[-1]
        deployment.check()
        time.sleep(0.05)
    raise AssertionError(f"{stream} kept flowing for {timeout:g} s")


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    with Deployment(tmp_path_factory.mktemp("faults")) as running:
        started = time.monotonic()
        for role in ("world", "actuator", "estimator"):
            running.start(role)
        wait_flowing(running, "state", started)
        running.start("commander")
        wait_flowing(running, "goal", started)
        yield running
        assert running.tracebacks() == {}
        assert running.goals_beyond_limits() == 0


def test_a_killed_commander_makes_the_actuator_hold_and_a_new_one_moves_the_arm(deployment):
    killed = deployment.kill("commander")
    last_goal = wait_quiet(deployment, "goal", timeout=10)
    last_command = deployment.recorder["command"].last_before(killed)
    assert last_goal - last_command < HOLD[0] + 0.5  # the hold comes with the command watchdog, and is the last goal
    deployment.check()
    restarted = deployment.start("commander")
    wait_flowing(deployment, "goal", restarted)


def test_a_killed_estimator_makes_the_actuator_hold_and_everything_resumes_on_restart(deployment):
    killed = deployment.kill("estimator")
    gone = wait_flowing(deployment, "estimator gone", killed, timeout=10)
    last_goal = wait_quiet(deployment, "goal", timeout=15)
    assert last_goal - gone < HOLD[1] + 0.5
    time.sleep(2)
    deployment.check()  # world and actuator kept running
    assert deployment.recorder["encoders"].after(gone + 1.0)  # and the actuator kept reading
    restarted = deployment.start("estimator")
    wait_flowing(deployment, "state", restarted)
    wait_flowing(deployment, "goal", restarted)  # the commander's moves get through again


def test_a_killed_actuator_leaves_the_estimator_running_and_comes_back(deployment):
    killed = deployment.kill("actuator")
    wait_quiet(deployment, "encoders", timeout=10)
    states_after = wait_flowing(deployment, "state", killed + QUIET_S, timeout=30)  # frames without readings
    deployment.check()
    restarted = deployment.start("actuator")
    wait_flowing(deployment, "encoders", restarted)
    wait_flowing(deployment, "goal", restarted)
    assert states_after > killed


def test_a_killed_world_leaves_actuator_and_estimator_waiting_and_they_reconnect(deployment):
    killed = deployment.kill("world")
    wait_quiet(deployment, "frame", timeout=10)
    time.sleep(3)  # longer than the actuator's 0.5 s staleness of the world's readings
    deployment.check()  # neither the actuator nor the estimator exited
    restarted = deployment.start("world")
    first_frame = wait_flowing(deployment, "frame", restarted)
    wait_flowing(deployment, "state", first_frame)
    wait_flowing(deployment, "encoders", first_frame)
    wait_flowing(deployment, "goal", first_frame)
    assert killed < first_frame
    logs = {p.name: p.read_text() for p in (deployment.out / "logs").glob("*.log")}
    estimator = logs[f"{deployment.current['estimator']}.log"]
    actuator = logs[f"{deployment.current['actuator']}.log"]
    assert "has gone: waiting for it" in estimator
    assert "the device stopped answering" in actuator and "the device answers again" in actuator


def test_a_frozen_subscriber_does_not_stall_the_publishers(deployment):
    frozen = subprocess.Popen([sys.executable, "-c", FROZEN_SUBSCRIBER, deployment.endpoint],
                              stdout=subprocess.PIPE, text=True)
    try:
        assert frozen.stdout.readline().strip() == "subscribed"
        frozen.send_signal(signal.SIGSTOP)
        stopped = time.monotonic()
        time.sleep(15)  # 2.8 MB frames at 5 fps: far beyond what the router queues for it
        for stream in ("state", "frame", "encoders", "goal"):
            arrivals = np.array(deployment.recorder[stream].after(stopped + 5))
            assert len(arrivals) >= 5 and np.max(np.diff(arrivals)) < 5.0, stream  # flowing, no multi-second stall
        deployment.check()
    finally:
        frozen.send_signal(signal.SIGCONT)
        frozen.kill()
        frozen.wait()


FROZEN_SUBSCRIBER = """
import sys, time, zenoh
config = zenoh.Config()
config.insert_json5("mode", '"client"')
config.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
with zenoh.open(config) as session:
    subscriber = session.declare_subscriber("fidex/**", lambda sample: None)
    print("subscribed", flush=True)
    while True:
        time.sleep(1)
"""


def test_garbage_and_stale_camera_frames_are_dropped_and_the_estimator_says_so(deployment):
    key = protocol.camera_image_key(deployment.robot.name)
    before = time.monotonic()
    frames = deployment.recorder["frame"]
    seq, stamp = next(v for v in reversed(frames.values) if v is not None)
    good = ImageHeader(deployment.robot.name, stamp - 10.0, seq, 640, 360)  # a frame from 10 s ago, replayed
    for _ in range(20):
        deployment.session.put(key, b"\x00" * 100, attachment=good.to_json())  # wrong pixel count
        deployment.session.put(key, bytes(640 * 360 * 3), attachment=b"{not json")
        deployment.session.put(key, bytes(640 * 360 * 3), attachment=good.to_json())  # stale
        time.sleep(0.05)
    wait_flowing(deployment, "state", time.monotonic())
    deployment.check()
    time.sleep(1.0)
    log = (deployment.out / "logs" / f"{deployment.current['estimator']}.log").read_text()
    said = [line for line in log.splitlines() if "dropped a frame" in line]
    assert any("bytes of pixels" in line for line in said) and any("not UTF-8 JSON" in line for line in said)
    assert any("a stale frame" in line for line in said)
    assert len(said) <= 6  # one line per kind of problem (and at 10 so far), not one per frame
    assert deployment.recorder["state"].after(before)

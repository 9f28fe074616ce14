"""`fidex demo` end to end: the world, the actuator and the estimator as real processes on a real
Zenoh router, the arm moved three ways, scored against the simulation's truth; and its shutdown."""

import json
import os
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from fidex.service import protocol
from fidex.service.protocol import EncoderMessage, OffsetsMessage, SimTruthMessage, StateMessage
from fidex.tools.demo.overlay import crop_around, tile_strip
from fidex.tools.demo.processes import Children
from zenoh_helpers import REPO, Inbox, config, free_endpoint, validate

pytestmark = pytest.mark.integration


def demo(out, endpoint, *extra):
    return subprocess.Popen([sys.executable, "-m", "fidex.tools.cli", "demo", "--headless", "--out", str(out),
                             "-l", endpoint, *extra], cwd=REPO, env={**os.environ, "MUJOCO_GL": "egl"},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop(process):
    """The demo stopped as a user would (it then stops its services), killed only if that fails."""
    if process.poll() is None:
        process.send_signal(signal.SIGINT)
        try:
            process.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()


def pids(stderr: str) -> list[int]:
    return [int(p) for p in re.findall(r"\(pid (\d+)\)", stderr)]


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_delta_refinement_beats_the_naive_move_and_outsiders_see_every_key(tmp_path):
    endpoint = free_endpoint()
    process = demo(tmp_path, endpoint, "--targets", "1")
    try:
        everything, states = Inbox(), Inbox()
        deadline = time.monotonic() + 60
        while True:  # a program from outside, as a client of the demo's router
            try:
                session = zenoh.open(config("-m", "client", "-e", endpoint))
                break
            except zenoh.ZError:
                assert time.monotonic() < deadline and process.poll() is None, "the demo's router never came up"
                time.sleep(0.2)
        with session, session.declare_subscriber("fidex/so100/**", everything), \
                session.declare_subscriber(protocol.state_key("so100"), states):
            validate(states.wait_for(1, timeout=60)[0], StateMessage)
            alive = {str(r.ok.key_expr) for r in session.liveliness().get(protocol.alive_pattern("so100"), timeout=5)}
            assert alive == {protocol.estimator_alive_key("so100"), protocol.actuator_alive_key("so100"),
                             protocol.camera_alive_key("so100")}
            for key, kind in ((protocol.calibrate_key("so100"), OffsetsMessage),
                              (protocol.latest_state_key("so100"), StateMessage)):
                deadline = time.monotonic() + 30  # calibrate errs until a frame had encoder readings
                while not (replies := [r.ok for r in session.get(key, timeout=5) if r.ok is not None]):
                    assert time.monotonic() < deadline, f"no answer on {key}"
                    time.sleep(0.2)
                validate(replies[0], kind)
            deadline = time.monotonic() + 60
            wanted = {protocol.encoders_key("so100"), protocol.command_key("so100"), protocol.state_key("so100"),
                      protocol.camera_image_key("so100")}
            while not wanted <= {str(s.key_expr) for s in list(everything.samples)}:
                assert time.monotonic() < deadline, "keys never seen from outside"
                time.sleep(0.2)
            validate(next(s for s in everything.samples if str(s.key_expr) == protocol.encoders_key("so100")),
                     EncoderMessage)
        stdout, stderr = process.communicate(timeout=240)
    finally:
        stop(process)
    assert process.returncode == 0, stderr
    assert "services stopped (estimator exit 0, actuator exit 0, world exit 0)" in stderr
    assert all(gone(pid) for pid in pids(stderr))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stopped"] is None
    ways = {o["way"]: o for o in summary["outcomes"]}
    assert list(ways) == ["naive", "calibrated", "calibrated + delta"]
    assert ways["calibrated + delta"]["ee_trans_mm"] < ways["naive"]["ee_trans_mm"]
    assert ways["calibrated + delta"]["ee_trans_mm"] < ways["calibrated"]["ee_trans_mm"]
    assert "| calibrated + delta | 1 |" in stdout and (tmp_path / "demo.png").stat().st_size > 10_000
    grasp = summary["grasp"]  # the world's truth: the puck up 3 cm and still there 2 s after the lift
    assert grasp["object"] == "puck" and grasp["reason"] is None, grasp
    assert grasp["success"] and grasp["lifted_mm"] >= 30 and grasp["holding"], grasp
    assert "grasp of the puck: lifted and held" in stdout
    assert not (tmp_path / "live.png").exists()  # --headless
    assert {p.name for p in (tmp_path / "logs").iterdir()} == {"world.log", "actuator.log", "estimator.log"}


def test_seconds_bound_the_run(tmp_path):
    process = demo(tmp_path, free_endpoint(), "--targets", "3", "--seconds", "6")
    _, stderr = process.communicate(timeout=120)
    assert process.returncode == 0, stderr
    # By the demo's own clock (each line says when since the start): the stop came once 6 s had
    # passed, not before, and only then were the services stopped, once. (On a loaded machine a
    # service may still be starting at 6 s and die of the signal before its handler is in: its exit
    # code is then the signal's, so only the stop itself is checked here.)
    said = re.findall(r"^\[\s*([\d.]+) s\] (.*)$", stderr, re.M)
    lines = [line for _, line in said]
    assert "stopping: --seconds 6 reached" in lines, stderr
    stopping = lines.index("stopping: --seconds 6 reached")
    assert float(said[stopping][0]) >= 6.0
    assert len([line for line in lines[stopping:] if line.startswith("services stopped")]) == 1, stderr
    assert len(pids(stderr)) == 3 and all(gone(pid) for pid in pids(stderr))
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stopped"] == "--seconds 6 reached"
    ways = [o["way"] for o in summary["outcomes"]]  # whatever was done, in order, even half a target
    assert ways == ["naive", "calibrated", "calibrated + delta"][:len(ways)]


def test_ctrl_c_stops_every_process_and_keeps_what_was_done(tmp_path):
    process = demo(tmp_path, free_endpoint(), "--targets", "3")
    try:
        deadline = time.monotonic() + 60
        lines = []
        while not any("estimator calibrated" in line for line in lines):
            assert time.monotonic() < deadline and process.poll() is None, "".join(lines)
            lines.append(process.stderr.readline())
        process.send_signal(signal.SIGINT)
        stdout, rest = process.communicate(timeout=60)
    finally:
        stop(process)
    stderr = "".join(lines) + rest
    assert process.returncode == 130, stderr
    assert "stopping: interrupted" in stderr and "Traceback" not in stderr
    assert len(pids(stderr)) == 3 and all(gone(pid) for pid in pids(stderr))
    assert json.loads((tmp_path / "summary.json").read_text())["stopped"] == "interrupted"


def test_killing_the_demo_stops_its_services_too(tmp_path):
    process = demo(tmp_path, free_endpoint(), "--targets", "3")
    try:
        lines = []
        while len(pids("".join(lines))) < 3:
            assert process.poll() is None, "".join(lines)
            lines.append(process.stderr.readline())
        process.kill()  # SIGKILL: the demo cannot stop anything itself
        process.wait()
        deadline = time.monotonic() + 20
        while not all(gone(pid) for pid in pids("".join(lines))):
            assert time.monotonic() < deadline, "services outlived the demo"
            time.sleep(0.1)
    finally:
        stop(process)


def test_a_busy_endpoint_is_one_line_not_a_traceback(tmp_path):
    endpoint = free_endpoint()
    with zenoh.open(config("-l", endpoint)):
        process = demo(tmp_path, endpoint)
        _, stderr = process.communicate(timeout=60)
    assert process.returncode == 1
    assert stderr.startswith("fidex demo: cannot open the Zenoh router on") and len(stderr.splitlines()) == 1


@pytest.mark.parametrize("command, argv, message", [
    ("demo", ["--targets", "0"], "--targets must be >= 1"),
    ("demo", ["--seconds", "-5"], "--seconds and --fps positive"),
    ("demo", ["--grasp", "teapot"], "unknown object 'teapot'"),
    ("demo", ["--grasp", "all"], "names 2 objects: the demo grasps one"),
    ("sim", ["--resolution", "8x8"], "at least 16x16"),
    ("sim", ["--physics-rate", "20"], "at least 50 Hz"),
])
def test_bad_options_are_one_line(tmp_path, command, argv, message):
    result = subprocess.run([sys.executable, "-m", "fidex.tools.cli", command, *argv, "-l", free_endpoint()], cwd=tmp_path,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.strip() == result.stderr.strip().splitlines()[0] and message in result.stderr, result.stderr
    assert not (tmp_path / "fidex-demo").exists()  # nothing started, nothing written


def test_crops_keep_the_aspect_and_stay_inside_the_image():
    image = np.zeros((720, 1280, 3), np.uint8)
    crop = crop_around(image, np.array([[1200.0, 700.0], [1270.0, 715.0]]))
    assert crop.shape[0] > 0 and abs(crop.shape[1] / crop.shape[0] - 1280 / 720) < 0.05
    assert tile_strip([[crop, crop], [crop]]).shape == (2 * round(crop.shape[0] * 480 / crop.shape[1]), 960, 3)


def test_fidex_move_brings_the_shared_simulated_arm_to_a_target(tmp_path):
    """`fidex move` as a user runs it, against `fidex sim`, `fidex actuate` and `fidex serve`."""
    endpoint = free_endpoint()
    router = zenoh.Config()
    router.insert_json5("mode", '"router"')
    router.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router.insert_json5("scouting/multicast/enabled", "false")
    client = ["-m", "client", "-e", endpoint]
    children = Children(tmp_path)
    with zenoh.open(router) as session:
        try:
            children.start("world", ["sim", *client])
            children.start("actuator", ["actuate", "--backend", "sim-world", *client])
            children.start("estimator", ["serve", "--camera-source", "zenoh", *client])
            deadline = time.monotonic() + 60
            while not [r for r in session.get(protocol.calibrate_key("so100"), timeout=1.0) if r.ok is not None]:
                children.check()
                assert time.monotonic() < deadline, "the estimator never calibrated"
            truth = SimTruthMessage.from_json(list(session.get(protocol.sim_truth_key("so100"), timeout=5))[0].ok
                                              .payload.to_bytes())
            target = {"elbow_flex": truth.joints["elbow_flex"] - np.radians(8),
                      "wrist_flex": truth.joints["wrist_flex"] + np.radians(5)}
            moved = subprocess.run([sys.executable, "-m", "fidex.tools.cli", "move", json.dumps(target), "--tolerance-deg",
                                    "0.3", *client], cwd=REPO, capture_output=True, text=True, timeout=120)
            assert moved.returncode == 0, moved.stdout + moved.stderr
            assert moved.stdout.splitlines()[0].startswith("move: max error")
            assert moved.stdout.strip().endswith("within tolerance")
            after = SimTruthMessage.from_json(list(session.get(protocol.sim_truth_key("so100"), timeout=5))[0].ok
                                              .payload.to_bytes())
        finally:
            codes = children.stop()
    assert codes == {"estimator": 0, "actuator": 0, "world": 0}
    for name, angle in target.items():  # the truth: the 0.3 deg tolerance plus ~3 sigma of the estimate's error
        assert abs(after.joints[name] - angle) < np.radians(0.6), name

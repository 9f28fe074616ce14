"""`fidex calibrate --sweep`: the real command against the simulated arm as separate processes
(`fidex sim`, `fidex actuate --backend sim-world`) on loopback Zenoh, its offsets against the
world's truth; and the user's mistakes, each one line."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import zenoh

from fidex_graph.synthetic.scenes import scene_camera
from fidex.service import protocol
from fidex.service.protocol import CameraInfoMessage, SimTruthMessage
from fidex.service.sim.faults import BACKLASH_RANGE_DEG
from fidex.tools import cli
from fidex.tools.demo.processes import Children
from zenoh_helpers import REPO, config, free_endpoint

SEED = 0  # a world whose first view holds the base, shoulder, wrist and jaw boards
JOINTS = ("shoulder_pan", "wrist_roll")  # one about a vertical axis, one the gripper's weight turns
# The sweep's offsets against the truth: within 3 sigma plus the world's largest play. On the simulated
# arm the links rest where the reading model does not put them (docs/calibration.md: an unloaded link
# coasts to the leading side of the play, a loaded one rests on its gravity side), and an offset fitted
# with a side wrong is off by up to the play. When the reading model learns those sides, tighten this.
OBSERVED_SIGMA_DEG = 0.2  # against the offset prior's 5.7 deg: the sweep observed the joint


def fidex_calibrate(*argv):
    args = cli.build_parser("calibrate").parse_args(["calibrate", *argv])
    return args.run(args)


def one_line(capsys, message):
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and lines[-1].startswith("fidex calibrate: ") and message in lines[-1], captured.err
    assert "Traceback" not in captured.err


@pytest.mark.parametrize("argv, message", [
    (["--sweep", "--live"], "one of --live and --sweep"),
    (["--sweep", "arm.png"], "--sweep looks with the Zenoh camera"),
    (["--sweep", "--share", "1.5"], "--share"),
    (["--sweep", "--levels", "1"], "--levels"),
    (["--sweep", "--speed", "3"], "--speed"),
    (["--sweep", "--joints", "elbow"], "unknown ['elbow']"),
    (["--sweep", "--timeout", "0"], "--timeout"),
    (["--sweep"], "pass --yes"),  # it would move the arm, and stdin is no terminal
])
def test_bad_sweep_options_fail_in_one_line(monkeypatch, capsys, argv, message):
    monkeypatch.setattr("sys.stdin", open("/dev/null"))
    assert fidex_calibrate(*argv) == 2
    one_line(capsys, message)


def test_without_an_actuator_the_sweep_says_so(capsys):
    endpoint = free_endpoint()
    camera = scene_camera(640, 360)
    info = CameraInfoMessage("so100", camera.width, camera.height, camera.camera_matrix, camera.distortion).to_json()
    with zenoh.open(config("-l", endpoint)) as session, session.declare_queryable(
            protocol.camera_info_key("so100"), lambda q: q.reply(protocol.camera_info_key("so100"), info),
            complete=True):
        assert fidex_calibrate("--sweep", "--yes", "--timeout", "1", "-e", endpoint) == 1
    one_line(capsys, "no encoder readings on fidex/so100/encoders (is `fidex actuate` running?)")


def test_without_a_camera_the_sweep_says_so(capsys):
    endpoint = free_endpoint()
    with zenoh.open(config("-l", endpoint)):
        assert fidex_calibrate("--sweep", "--yes", "--timeout", "1", "-e", endpoint) == 1
    one_line(capsys, "no camera answered on fidex/so100/camera/info")


@pytest.mark.integration
def test_the_sweep_on_the_simulated_arm_finds_its_offsets(tmp_path):
    endpoint = free_endpoint()
    client = ["-m", "client", "-e", endpoint]  # of the test's router, as `fidex demo` runs its services
    children = Children(tmp_path / "logs")
    with zenoh.open(config("-m", "router", "-l", endpoint)) as session:
        try:
            # 1280x720: at 640x360 the wrist's and the gripper's markers are too small to find.
            children.start("world", ["sim", "--seed", str(SEED), "--resolution", "1280x720", "--fps", "5", *client])
            children.start("actuator", ["actuate", "--backend", "sim-world", "--no-estimator", *client])
            sweep = subprocess.run([sys.executable, "-m", "fidex.tools.cli", "calibrate", "--sweep", "--yes", "--json",
                                    "--cycles", "1", "--levels", "2", "--share", "0.3", "--joints", ",".join(JOINTS),
                                    "--speed", "1.0", "--timeout", "30", *client],
                                   cwd=REPO, capture_output=True, text=True, timeout=600)
            children.check()
            replies = [r.ok for r in session.get(protocol.sim_truth_key("so100"), timeout=10) if r.ok is not None]
            assert replies, "the world gave no truth"
            truth = SimTruthMessage.from_json(replies[0].payload.to_bytes())
        finally:
            children.stop()
    assert sweep.returncode == 0, sweep.stderr
    assert "stop " in sweep.stderr and "tracked" in sweep.stderr  # progress while it moves and solves
    out = json.loads(sweep.stdout)
    for name in JOINTS:
        error = math.degrees(abs(out["offsets_rad"][name] - truth.offsets[name]))
        sigma = math.degrees(out["offset_sigmas_rad"][name])
        assert sigma < OBSERVED_SIGMA_DEG and error < 3 * sigma + max(BACKLASH_RANGE_DEG), (name, error, sigma)
        assert abs(out["play_rad"][name]) < np.radians(2 * max(BACKLASH_RANGE_DEG)) and out["play_sigmas_rad"][name] > 0
    assert out["frames"] > 0

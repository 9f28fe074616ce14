"""`fidex calibrate`: offsets from a rendered image of the simulated arm against its true offsets,
from a stand-in estimator's queryable on loopback Zenoh, and the guards around writing LeRobot's
calibration file."""

import io
import json
import math

import cv2
import numpy as np
import pytest
import zenoh

from fidex_graph.solve import motor_map
from fidex_graph.vision.camera import save_camera_yaml
from fidex_graph.solve.motor_map import JointMap
from fidex.service import protocol
from fidex.service.actuator.lerobot_calibration import MotorCalibration, load_calibration, save_calibration
from fidex.service.protocol import ErrorMessage, OffsetsMessage
from zenoh_helpers import config, free_endpoint
from fidex.tools import cli
from fidex.tools.calibrate_command import CalibrateError, read_motor_map

SEED = 16  # `fidex estimate --demo`'s scene: five boards in view


def fidex_calibrate(*argv):
    args = cli.build_parser("calibrate").parse_args(["calibrate", *argv])
    return args.run(args)


@pytest.fixture(scope="module")
def scene(so100, tmp_path_factory):
    """(image, camera.yaml, encoders.json, true offsets in rad) of one simulated view."""
    from fidex.service.sim import sample_world

    folder = tmp_path_factory.mktemp("scene")
    with sample_world(so100, np.random.default_rng(SEED)) as world:
        cv2.imwrite(str(folder / "arm.png"), world.render())
        save_camera_yaml(folder / "camera.yaml", world.camera)
        (folder / "encoders.json").write_text(json.dumps(world.encoder_readings()))
        truth = world.true_offsets
    return folder / "arm.png", folder / "camera.yaml", folder / "encoders.json", truth


@pytest.fixture
def no_tty(monkeypatch):
    monkeypatch.setattr("sys.stdin", io.StringIO(""))


def image_args(scene):
    image, camera, encoders, _ = scene
    return [str(image), "--camera", str(camera), "--encoders", str(encoders)]


def test_offsets_from_a_rendered_image_match_the_true_offsets(scene, capsys):
    assert fidex_calibrate(*image_args(scene), "--json") == 0
    out = json.loads(capsys.readouterr().out)
    truth = scene[3]
    observed = [name for name, seen in out["observed"].items() if seen]
    assert len(observed) >= 4
    for name in observed:
        assert abs(out["offsets_rad"][name] - truth[name]) < 3 * out["offset_sigmas_rad"][name], name


def test_the_table_has_one_row_per_joint(so100, scene, capsys):
    assert fidex_calibrate(*image_args(scene)) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].split() == ["joint", "offset_deg", "sigma_deg", "observed"]
    assert [line.split()[0] for line in lines[1:]] == list(so100.model.joint_names)


@pytest.mark.parametrize("argv, message", [
    ([], "give an image"),
    (["missing.png", "--camera", "{camera}", "--encoders", "{encoders}"], "cannot read image"),
    (["{image}", "--camera", "{camera}", "--encoders", "{bad}"], "names"),
    (["--live", "{image}"], "--live asks the estimator"),
    (["{image}", "--camera", "{camera}", "--encoders", "{encoders}", "--motor-map", "m.json"], "give --write"),
])
def test_bad_inputs_fail_in_one_line(scene, tmp_path, capsys, argv, message):
    image, camera, encoders, _ = scene
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"elbow_flex": 0.1}))
    paths = {"image": image, "camera": camera, "encoders": encoders, "bad": bad}
    assert fidex_calibrate(*[a.format(**paths) for a in argv]) != 0
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1 and lines[0].startswith("fidex calibrate: ") and message in lines[0]


def offsets_reply(so100, offsets, sigmas):
    return OffsetsMessage("so100", 0.0, 0, dict(zip(so100.model.joint_names, offsets)),
                          dict(zip(so100.model.joint_names, sigmas)), 3).to_json()


def stand_in_estimator(session, reply):
    """A queryable on the calibrate key answering `reply` (an OffsetsMessage JSON), or an error (None)."""
    def answer(query):
        if reply is None:
            query.reply_err(ErrorMessage("so100", "no encoder offsets estimated yet").to_json())
        else:
            query.reply(protocol.calibrate_key("so100"), reply)
    return session.declare_queryable(protocol.calibrate_key("so100"), answer, complete=True)


def test_live_asks_a_running_estimator(so100, capsys):
    endpoint = free_endpoint()
    n = len(so100.model.joint_names)
    with zenoh.open(config("-l", endpoint)) as session, \
            stand_in_estimator(session, offsets_reply(so100, [0.01] * n, [0.02] * n)):
        assert fidex_calibrate("--live", "--json", "-e", endpoint) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["offsets_rad"] == dict.fromkeys(so100.model.joint_names, 0.01)
    assert set(out["observed"].values()) == {None}


def test_live_reports_the_estimators_error_or_its_absence(capsys):
    endpoint = free_endpoint()
    with zenoh.open(config("-l", endpoint)) as session, stand_in_estimator(session, None):
        assert fidex_calibrate("--live", "-e", endpoint) == 1
    assert "no encoder offsets estimated yet" in capsys.readouterr().err
    assert fidex_calibrate("--live", "--timeout", "0.5", "-e", free_endpoint()) == 1
    assert "no estimator answered" in capsys.readouterr().err


@pytest.fixture
def lerobot_file(so100, tmp_path):
    path = tmp_path / "my_arm.json"
    save_calibration({name: MotorCalibration(i + 1, 0, 0, 1000, 3000)
                      for i, name in enumerate(so100.model.joint_names)}, path)
    return path


@pytest.fixture(params=["signs", "smooth"])
def signs(so100, tmp_path, request):
    """This arm's wrist_roll servo turning against the robot's LeRobot map: as +1/-1 per joint, or as
    `fidex smooth`'s motor map."""
    signs = {name: joint.sign for name, joint in so100.facts.lerobot_map.items()}
    signs["wrist_roll"] *= -1
    path = tmp_path / "motor_map.json"
    if request.param == "signs":
        path.write_text(json.dumps(signs))
    else:
        maps = [JointMap(sign * math.pi / 180, 0.01, 1e-5, 0.002) for sign in signs.values()]
        motor_map.write(path, so100.model.joint_names, maps, "a recording")
    return path


def test_a_motor_map_without_scales_is_one_line(so100, tmp_path):
    path = tmp_path / "map.json"
    path.write_text(json.dumps({"schema": "fidex.motor_map/1", "joints": {"elbow_flex": {"offset_rad": 0.1}}}))
    with pytest.raises(CalibrateError, match="non-zero `scale`"):
        read_motor_map(path, so100)


def live_write(so100, endpoint, *argv):
    n = len(so100.model.joint_names)
    sigmas = [0.01] * (n - 1) + [0.5]  # the gripper too uncertain to write
    with zenoh.open(config("-l", endpoint)) as session, \
            stand_in_estimator(session, offsets_reply(so100, [0.02] * n, sigmas)):
        return fidex_calibrate("--live", "-e", endpoint, *argv)


def test_write_without_yes_on_a_pipe_refuses_and_changes_nothing(so100, lerobot_file, signs, no_tty, capsys):
    before = lerobot_file.read_text()
    assert live_write(so100, free_endpoint(), "--write", str(lerobot_file), "--motor-map", str(signs)) == 1
    assert "pass --yes" in capsys.readouterr().err.strip().splitlines()[-1]
    assert lerobot_file.read_text() == before and not lerobot_file.with_name("my_arm.json.bak").exists()


def lerobot_degrees(actual, motor):
    """LeRobot's degrees of a raw encoder position under one file entry: present = actual - H."""
    return (actual - motor.homing_offset - (motor.range_min + motor.range_max) / 2) * 360 / 4095


def assert_moved_by(before, after, name, offset_rad, sign):
    """Every raw position of the old window reads sign * offset more LeRobot degrees (a quarter tick)."""
    old, new = before[name], after[name]
    for actual in range(old.range_min + old.homing_offset, old.range_max + old.homing_offset, 97):
        change = lerobot_degrees(actual, new) - lerobot_degrees(actual, old)
        assert change == pytest.approx(sign * math.degrees(offset_rad), abs=360 / 4095 / 4 + 1e-9), name
    assert new.range_min + new.homing_offset <= old.range_min + old.homing_offset  # the motion still fits
    assert new.range_max + new.homing_offset >= old.range_max + old.homing_offset
    assert new.drive_mode == (1 if sign < 0 else 0)


def test_write_with_yes_moves_the_chosen_joints_and_keeps_a_backup(so100, lerobot_file, signs, no_tty, capsys):
    before = load_calibration(lerobot_file)
    assert live_write(so100, free_endpoint(), "--write", str(lerobot_file), "--motor-map", str(signs), "--yes") == 0
    err = capsys.readouterr().err
    after = load_calibration(lerobot_file)
    for name in ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex"):
        assert_moved_by(before, after, name, 0.02, so100.facts.lerobot_map[name].sign)
    assert after["wrist_roll"] == before["wrist_roll"] and after["gripper"] == before["gripper"]
    assert "wrist_roll: its servo turns against the robot's LeRobot map" in err and "gripper: sigma" in err
    assert load_calibration(lerobot_file.with_name("my_arm.json.bak")) == before


def test_write_without_a_motor_map_goes_by_the_robots_map(so100, lerobot_file, no_tty, capsys):
    before = load_calibration(lerobot_file)
    assert live_write(so100, free_endpoint(), "--write", str(lerobot_file), "--yes") == 0
    after = load_calibration(lerobot_file)
    for name in so100.model.joint_names[:-1]:  # the gripper's sigma is too wide
        assert_moved_by(before, after, name, 0.02, so100.facts.lerobot_map[name].sign)
    assert after["shoulder_pan"].drive_mode == 1  # the SO-100's pan counts against Menagerie's axis


@pytest.mark.parametrize("write, message", [
    ("missing", "no such calibration file"),
    ("broken", "cannot read calibration"),
    ("edge", "where readings wrap"),
])
def test_a_file_that_cannot_take_the_offsets_is_one_line_and_unchanged(so100, tmp_path, no_tty, capsys, write,
                                                                       message):
    path = tmp_path / "my_arm.json"
    if write == "broken":
        path.write_text("{")
    elif write == "edge":  # a recorded range already at the encoder's end: no room to grow
        save_calibration({name: MotorCalibration(i + 1, 0, 0, 0, 4000)
                          for i, name in enumerate(so100.model.joint_names)}, path)
    before = path.read_text() if path.exists() else None
    assert live_write(so100, free_endpoint(), "--write", str(path), "--yes") == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[-1].startswith("fidex calibrate: ") and message in lines[-1]
    assert all(line.startswith(("fidex calibrate: ", "not writing ")) for line in lines)  # no traceback
    assert (path.read_text() if path.exists() else None) == before
    assert not path.with_name("my_arm.json.bak").exists()


def test_a_robot_without_a_lerobot_map_cannot_write(so100, lerobot_file, tmp_path, no_tty, capsys):
    folder = tmp_path / "so100"  # the robot's name is its folder's, as the stand-in estimator answers
    folder.mkdir()
    for name in ("so100.urdf", "exoskeleton.toml"):
        (folder / name).write_text((so100.folder / name).read_text())
    toml = (so100.folder / "robot.toml").read_text()
    (folder / "robot.toml").write_text(toml[:toml.index("\n# LeRobot's angles against")] + "\n")
    before = lerobot_file.read_text()
    assert live_write(so100, free_endpoint(), "--robot", str(folder), "--write", str(lerobot_file), "--yes") == 1
    assert "no [lerobot] map" in capsys.readouterr().err.strip().splitlines()[-1]
    assert lerobot_file.read_text() == before


def test_write_asks_on_a_terminal(so100, lerobot_file, signs, monkeypatch, capsys):
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    monkeypatch.setattr("sys.stdin", Terminal("n\n"))
    before = lerobot_file.read_text()
    assert live_write(so100, free_endpoint(), "--write", str(lerobot_file), "--motor-map", str(signs)) == 1
    assert "[y/N]" in capsys.readouterr().err and lerobot_file.read_text() == before
    monkeypatch.setattr("sys.stdin", Terminal("y\n"))
    assert live_write(so100, free_endpoint(), "--write", str(lerobot_file), "--motor-map", str(signs)) == 0
    assert lerobot_file.read_text() != before

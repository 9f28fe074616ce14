"""`fidex estimate` as a user runs it: files in, JSON Lines out, one clear line per mistake; and
`fidex --help`, which loads no subcommand."""

import importlib
import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from fidex_graph.vision.camera import save_camera_yaml
from fidex_graph.synthetic.scenes import render_scene, sample_scene, simulated_encoders
from fidex.tools.cli import COMMANDS, build_parser, main

pytestmark = pytest.mark.integration

HEAVY_MODULES = {"zenoh", "cv2", "gtsam", "mujoco"}  # what the subcommands import, most of fidex's start-up time
REQUIRED_KEYS = {"image", "status", "reason", "joints", "joint_sigmas", "base_T_camera", "boards", "solve_ms",
                 "total_ms", "camera_matrix"}


@pytest.fixture(scope="module")
def scene_files(so100, tmp_path_factory):
    """Two rendered images, their camera YAML and per-image encoder readings."""
    folder = tmp_path_factory.mktemp("scenes")
    paths, readings, scenes = [], [], []
    for seed in (13, 16):
        rng = np.random.default_rng(seed)
        scene = sample_scene(so100, rng)
        path = folder / f"scene{seed}.png"
        cv2.imwrite(str(path), render_scene(so100, scene, rng))
        values, _ = simulated_encoders(so100, scene.angles, rng)
        paths.append(path)
        readings.append(dict(zip(so100.model.joint_names, values.tolist())))
        scenes.append(scene)
    camera = folder / "camera.yaml"
    save_camera_yaml(camera, scenes[0].camera)
    encoders = folder / "encoders.jsonl"
    encoders.write_text("".join(json.dumps(r) + "\n" for r in readings))
    return paths, camera, encoders, scenes


def run(capsys, *argv):
    code = main(["estimate", *map(str, argv)])
    captured = capsys.readouterr()
    return code, [json.loads(line) for line in captured.out.splitlines()], captured.err


def test_images_with_camera_and_encoders(capsys, scene_files, so100):
    paths, camera, encoders, scenes = scene_files
    code, rows, err = run(capsys, *paths, "--camera", camera, "--encoders", encoders)
    assert code == 0, err
    assert len(rows) == 2
    for row, scene, path in zip(rows, scenes, paths):
        assert REQUIRED_KEYS <= set(row) and row["image"] == str(path)
        assert row["status"] == "ok", row["reason"]
        errors = np.array([row["joints"][n] for n in so100.model.joint_names]) - scene.angles
        assert np.all(np.abs(errors) < np.radians(1))
        assert set(row["offsets"]) == set(so100.model.joint_names)
        base_T_camera = np.array(row["base_T_camera"])
        assert base_T_camera.shape == (4, 4)
        assert np.linalg.norm(base_T_camera[:3, 3] - scene.base_T_camera[:3, 3]) < 0.005


def test_objects_are_located_in_the_base_frame(capsys, so100, tmp_path):
    # The puck and the cube on the table in a rendered photo: their poses against the truth, within
    # their sigmas' reach; an object asked for but not in view is absent.
    from fidex_graph.model.objects import load_object, standing_pose

    rng = np.random.default_rng(13)
    scene = sample_scene(so100, rng)
    table = so100.facts.base_p_workspace.copy()
    placed = {}
    for name, offset, yaw in (("puck", (0.04, -0.05), 0.4), ("cube", (-0.04, 0.05), -0.9)):
        spec = load_object(name)
        placed[name] = (spec, standing_pose(spec, table[:2] + offset, yaw, so100.facts.mounting_plane_z))
    path, camera = tmp_path / "objects.png", tmp_path / "camera.yaml"
    cv2.imwrite(str(path), render_scene(so100, scene, rng, objects=list(placed.values())))
    save_camera_yaml(camera, scene.camera)
    code, rows, err = run(capsys, path, "--camera", camera, "--objects", "all")
    assert code == 0, err
    located = rows[0]["objects"]
    assert set(located) == {"puck", "cube"}, (rows[0]["markers_detected"], located.keys())
    for name, (spec, truth) in placed.items():
        base_T_object = np.array(located[name]["base_T_object"])
        sigma_m = np.array(located[name]["sigmas"]["translation_m"])
        assert np.linalg.norm(base_T_object[:3, 3] - truth[:3, 3]) < max(0.005, 4 * np.linalg.norm(sigma_m)), name
        assert located[name]["markers"] >= 2
    code, _, err = run(capsys, path, "--camera", camera, "--objects", "marble")
    assert code == 2 and err.count("\n") == 1 and "unknown object 'marble'" in err


def test_uncalibrated_photo_estimates_focal_and_says_degraded(capsys, scene_files):
    paths, _, _, _ = scene_files
    code, rows, _ = run(capsys, paths[0])
    assert code == 0
    assert rows[0]["status"] == "degraded" and "focal length estimated" in rows[0]["reason"]
    assert abs(rows[0]["camera_matrix"][0][0] - 900) < 20


def test_unreadable_image_is_one_line_and_the_rest_still_run(capsys, scene_files, tmp_path):
    paths, camera, _, _ = scene_files
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"not a png")
    code, rows, err = run(capsys, paths[0], tmp_path / "missing.png", junk, "--camera", camera)
    assert code == 1
    assert len(rows) == 1
    assert err.count("\n") == 2 and "cannot read image" in err and "Traceback" not in err


@pytest.mark.parametrize("argv,message", [
    (["--robot", "r2d2"], "unknown robot 'r2d2'"),
    (["--camera", "/nonexistent.yaml"], "no such camera file"),
    (["--encoders", "/nonexistent.json"], "cannot read encoder file"),
])
def test_bad_inputs_give_one_clear_line(capsys, scene_files, argv, message):
    code, rows, err = run(capsys, scene_files[0][0], *argv)
    assert code == 2 and rows == []
    assert message in err and err.count("\n") == 1 and "Traceback" not in err


def test_bad_yaml_and_bad_encoders(capsys, scene_files, tmp_path):
    paths, camera, _, _ = scene_files
    bad_yaml = tmp_path / "bad.yaml"
    bad_yaml.write_text("%YAML:1.0\nimage_width: 10\n")
    code, _, err = run(capsys, paths[0], "--camera", bad_yaml)
    assert code == 2 and "no camera_matrix" in err
    short = tmp_path / "short.jsonl"
    short.write_text('{"shoulder_pan": 0.1}\n')
    code, _, err = run(capsys, *paths, "--camera", camera, "--encoders", short)
    assert code == 2 and "1 readings for 2 images" in err
    partial = tmp_path / "partial.json"
    partial.write_text('{"shoulder_pan": 0.1}')
    code, rows, err = run(capsys, paths[0], "--camera", camera, "--encoders", partial)
    assert code == 1 and rows == [] and "missing" in err and "Traceback" not in err


def test_demo_and_console_script():
    done = subprocess.run([sys.executable, "-m", "fidex.tools.cli", "estimate", "--demo", "--objects", "all"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    row = json.loads(done.stdout)
    assert row["status"] == "ok" and "camera position error" in done.stderr
    # The puck and the cube on the simulated table, located against the world's truth.
    assert set(row["objects"]) == {"puck", "cube"}
    for name, error_mm, sigma_mm in re.findall(r"(\w+): position error ([\d.]+) mm \(sigma ([\d.]+) mm\)", done.stderr):
        assert float(error_mm) < max(5.0, 4 * float(sigma_mm)), (name, error_mm, sigma_mm)
    helped = subprocess.run([sys.executable, "-m", "fidex.tools.cli", "estimate", "--help"], capture_output=True, text=True)
    assert helped.returncode == 0 and "--encoders" in helped.stdout and "examples:" in helped.stdout


def test_demo_of_the_so101():
    """The SO-101's simulated world, detector and estimator through the command: an answer for
    every joint, in its own joint names."""
    done = subprocess.run([sys.executable, "-m", "fidex.tools.cli", "estimate", "--demo", "--robot", "so101",
                           "--seed", "1"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    row = json.loads(done.stdout)
    assert row["robot"] == "so101" and row["status"] in ("ok", "degraded")
    assert list(row["joints"]) == ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll",
                                   "gripper"]
    assert "base" in row["boards"] and "camera position error" in done.stderr


def test_fidex_help_lists_every_command_and_imports_none_of_their_heavy_modules():
    done = subprocess.run([sys.executable, "-X", "importtime", "-m", "fidex.tools.cli", "--help"], capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert all(re.search(rf"^ +{name} ", done.stdout, re.M) for name in COMMANDS)
    # -X importtime writes one line per module imported: "import time: self | cumulative | name"
    imported = {line.rsplit("|", 1)[1].strip().split(".")[0] for line in done.stderr.splitlines()
                if line.startswith("import time:")}
    assert not imported & HEAVY_MODULES


@pytest.mark.parametrize("command", COMMANDS)
def test_each_command_help_shows_its_description_options_and_examples(command, capsys):
    module = importlib.import_module(COMMANDS[command][0])
    with pytest.raises(SystemExit) as exited:
        build_parser(command).parse_args([command, "--help"])
    shown = capsys.readouterr().out
    assert exited.value.code == 0 and shown.startswith(f"usage: fidex {command} ")
    assert " ".join(module.DESCRIPTION.split()[:4]) in " ".join(shown.split())
    assert module.EXAMPLES.strip().splitlines()[0] in shown
    assert len(re.findall(r"^ +-", shown, re.M)) > 1  # its own options besides -h

"""A dataset written by LeRobot 0.4.4's own `LeRobotDataset` recorder, labelled by `fidex smooth
--write-dataset`, and the copy opened by LeRobot's own loader.

The frames are the synthetic renderer's (fidex_graph.synthetic.scenes.render_scene: the boards of
the arm at known angles, no MuJoCo in LeRobot's environment) handed to LeRobot as a recorder would
hand them a camera's, so LeRobot encodes the video itself (SVT-AV1, its defaults). The readings are
LeRobot's degrees of known true angles: each servo's reading = sign * (angle - offset) in degrees
around a mid-range zero, two servos counting backwards, the gripper in percent of its range
(lerobot_dataset_fixture.lerobot_readings). Expected values come from those angles and that map.

Needs lerobot (marker `lerobot`, run by `.ci/run 4`).
"""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from fidex_graph.model.robots import load_robot
from fidex_graph.synthetic.scenes import Scene, render_scene, sample_scene
from fidex_graph.synthetic.trajectories import waypoint_trajectory
from fidex_graph.vision.camera import save_camera_yaml
from lerobot_dataset_fixture import STATE_NAMES, TASK, VIDEO_KEY, lerobot_readings, true_motor_map

pytestmark = pytest.mark.lerobot
RATE_HZ = 30
EPISODE_FRAMES = 60
OFFSET_SIGMA_DEG = 2.0
TICK_RAD = 2 * np.pi / 4096
# The smoothed angle through the motor map's inverse, in LeRobot's units, against the truth's
# reading: a wrong column, order or sign is tens of units off; the accuracy is the video tests'.
AGREEMENT_UNITS = 1.5


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """Two episodes recorded through LeRobot's own writer, and their truth."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    robot = load_robot("so100")
    rng = np.random.default_rng(11)
    scene = sample_scene(robot, rng)
    trajectory = waypoint_trajectory(robot, rng, 2 * EPISODE_FRAMES / RATE_HZ, RATE_HZ, seen_by=scene)
    offsets = np.radians(rng.normal(0.0, OFFSET_SIGMA_DEG, len(robot.model.joint_names)))
    readings_rad = np.round((trajectory.angles - offsets) / TICK_RAD) * TICK_RAD
    readings = lerobot_readings(readings_rad, robot.model.joint_names)

    folder = tmp_path_factory.mktemp("lerobot")
    root = folder / "so100_recorded"
    height, width = scene.camera.height, scene.camera.width
    features = {"observation.state": {"dtype": "float32", "shape": (len(STATE_NAMES),), "names": list(STATE_NAMES)},
                VIDEO_KEY: {"dtype": "video", "shape": (height, width, 3), "names": ["height", "width", "channels"]}}
    dataset = LeRobotDataset.create(repo_id="fidex/so100_recorded", fps=RATE_HZ, root=root, robot_type="so100_follower",
                                    features=features, use_videos=True)
    for t, angles in enumerate(trajectory.angles):
        bgr = render_scene(robot, Scene(angles, scene.base_T_camera, scene.camera), rng)
        dataset.add_frame({"observation.state": readings[t].astype(np.float32),
                           VIDEO_KEY: cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), "task": TASK})
        if (t + 1) % EPISODE_FRAMES == 0:
            dataset.save_episode()
    dataset.finalize()
    camera_yaml = folder / "camera.yaml"
    save_camera_yaml(camera_yaml, scene.camera)
    return dict(robot=robot, root=root, folder=folder, camera_yaml=camera_yaml, truth=trajectory.angles,
                offsets=offsets, readings=readings)


def test_lerobot_opens_the_labelled_copy_of_a_dataset_it_recorded(recorded):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, copy = recorded["folder"] / "smoothed", recorded["folder"] / "so100_recorded_fidex"
    run = subprocess.run([sys.executable, "-m", "fidex.tools.cli", "smooth", str(recorded["root"]),
                          "--camera", str(recorded["camera_yaml"]), "--out", str(out), "--write-dataset", str(copy),
                          "--workers", "1"], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr
    names = recorded["robot"].model.joint_names
    mapped = json.loads((out / "motor_map.json").read_text())["joints"]
    arm_mapped = [name for name in mapped if name != "gripper"]
    assert len(arm_mapped) >= 3, mapped

    labelled = LeRobotDataset("fidex/so100_recorded_fidex", root=copy)
    assert labelled.num_episodes == 2 and labelled.num_frames == 2 * EPISODE_FRAMES
    for key in ("observation.state.fidex", "observation.state.fidex_sigma"):
        assert tuple(labelled.features[key]["shape"]) == (len(STATE_NAMES),), labelled.features[key]
        assert labelled.features[key]["names"] == list(STATE_NAMES)
        assert key in labelled.meta.stats, sorted(labelled.meta.stats)
    rows = labelled.hf_dataset.with_format("numpy")
    state = np.stack(rows["observation.state"])
    fidex_state, fidex_sigma = np.stack(rows["observation.state.fidex"]), np.stack(rows["observation.state.fidex_sigma"])
    assert np.array_equal(np.stack(rows["episode_index"]), np.repeat([0, 1], EPISODE_FRAMES))
    assert np.allclose(state, recorded["readings"], atol=1e-4)  # the recording itself untouched

    scales, intercepts = true_motor_map(recorded["offsets"], names)
    for j, column in enumerate(STATE_NAMES):
        joint = names.index(column.removesuffix(".pos"))
        if names[joint] not in mapped:
            assert np.isnan(fidex_state[:, j]).all(), column  # never guessed
            continue
        truth_reading = (recorded["truth"][:, joint] - intercepts[joint]) / scales[joint]
        assert np.median(np.abs(fidex_state[:, j] - truth_reading)) < AGREEMENT_UNITS, column
        assert (fidex_sigma[:, j] > 0).all(), column

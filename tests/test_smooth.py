"""`fidex smooth` end to end on recordings the tests make: a MuJoCo render written as H.264 with
PyAV (readings beside it in a .jsonl), and LeRobotDataset folders written in LeRobot's layout with
the same frames, readings in LeRobot's degrees, two servos counting against the URDF's axis and
the gripper in percent of its range. Ground truth comes from the simulator."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from fidex_graph.vision.camera import save_camera_yaml
from fidex_graph.recordings import open_recording
from fidex_graph.model.robots import load_robot
from fidex.tools.bench.tracking import simulated_recording
from fidex.service.sim.recorder import record
from lerobot_dataset_fixture import STATE_NAMES, encode_video, lerobot_readings, true_motor_map, write_lerobot_dataset
from rerun_reader import read_recording

pytestmark = pytest.mark.integration

SECONDS = 5.0
RATE_HZ = 30


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A rendered recording: frames, readings (rad, fidex's convention), truth and the arm's faults."""
    robot = load_robot("so100")
    world, trajectory, events = simulated_recording(robot, np.random.default_rng([1, 7, 0]), SECONDS)
    frames, readings, truth, cameras = [], [], [], []
    with world:
        for frame in record(world, trajectory, RATE_HZ, events):
            frames.append(frame.image)
            readings.append([frame.readings[n] for n in robot.model.joint_names])
            truth.append(frame.true_angles)
            cameras.append(frame.true_base_T_camera)
        camera = world.camera
        offsets, play = world.faults.offsets_rad.copy(), world.faults.backlash_rad.copy()
    folder = tmp_path_factory.mktemp("recording")
    camera_yaml = folder / "camera.yaml"
    save_camera_yaml(camera_yaml, camera)
    return dict(robot=robot, frames=frames, readings=np.array(readings), truth=np.array(truth),
                cameras=np.array(cameras), offsets=offsets, play=play, camera_yaml=camera_yaml, folder=folder, events=events)


def fidex(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fidex.tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout)


def read_states(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def joint_errors_deg(states: list[dict], truth: np.ndarray, names) -> np.ndarray:
    return np.degrees(np.abs(np.array([[s["joints"][n] for n in names] for s in states]) - truth))


@pytest.fixture(scope="module")
def video(recording):
    folder = recording["folder"]
    path = folder / "arm.mp4"
    encode_video(path, recording["frames"], RATE_HZ, options={"crf": "18", "g": "30"})
    encoders = folder / "readings.jsonl"
    names = recording["robot"].model.joint_names
    encoders.write_text("".join(json.dumps(dict(zip(names, row.tolist()))) + "\n" for row in recording["readings"]))
    return path, encoders


@pytest.fixture(scope="module")
def smoothed_video(recording, video, tmp_path_factory):
    path, encoders = video
    out = tmp_path_factory.mktemp("smoothed")
    run = fidex("smooth", str(path), "--camera", str(recording["camera_yaml"]), "--encoders", str(encoders),
                "--out", str(out), "--overlay", "--rerun")
    assert run.returncode == 0, run.stderr
    return out, run


def test_a_video_is_smoothed_frame_for_frame_better_than_the_causal_filter(recording, smoothed_video, tmp_path):
    out, run = smoothed_video
    names = recording["robot"].model.joint_names
    states = read_states(out / "states.jsonl")
    assert [s["frame"] for s in states] == list(range(len(recording["frames"])))
    assert np.allclose([s["stamp"] for s in states], np.arange(len(states)) / RATE_HZ, atol=1e-3)
    assert all(s["status"] != "failed" and s["joints"] for s in states), "every frame answered"

    causal_out = tmp_path / "causal"
    path, encoders = recording["folder"] / "arm.mp4", recording["folder"] / "readings.jsonl"
    causal = fidex("smooth", str(path), "--camera", str(recording["camera_yaml"]), "--encoders", str(encoders),
                   "--out", str(causal_out), "--causal")
    assert causal.returncode == 0, causal.stderr
    causal_states = read_states(causal_out / "states.jsonl")
    batch_errors = joint_errors_deg(states, recording["truth"], names)
    causal_errors = joint_errors_deg(causal_states, recording["truth"], names)
    assert np.median(batch_errors) < np.median(causal_errors)

    sigmas = np.degrees([[s["joint_sigmas"][n] for n in names] for s in states])
    assert np.mean(batch_errors <= 3 * sigmas) >= 0.9
    camera_mm = 1e3 * np.linalg.norm(np.array([s["base_T_camera"] for s in states])[:, :3, 3]
                                     - recording["cameras"][:, :3, 3], axis=1)
    assert np.median(camera_mm) < 2.0


def test_the_summary_reports_the_calibration_and_the_run(recording, smoothed_video):
    out, run = smoothed_video
    summary = json.loads((out / "summary.json").read_text())
    assert summary["schema"] == "fidex.smooth_summary/1" and summary["smoothing"] == "batch"
    assert summary["frames"] == len(recording["frames"])
    assert summary["seconds"] == pytest.approx((summary["frames"] - 1) / RATE_HZ, abs=1e-3)
    # The rate is the frames over the processing time (each rounded as written), and the run says so.
    assert summary["processing_s"] > 0
    assert summary["frames_per_s"] == pytest.approx(summary["frames"] / summary["processing_s"], rel=1e-3, abs=0.01)
    assert f"{summary['frames']} frames in {summary['processing_s']:.1f} s ({summary['frames_per_s']:.1f} frames/s)" \
        in run.stderr
    assert sum(summary["status_counts"].values()) == summary["frames"]
    names = recording["robot"].model.joint_names
    error = np.array([summary["offsets"][n] - recording["offsets"][j] for j, n in enumerate(names)])
    sigma = np.array([summary["offset_sigmas"][n] for n in names])
    # A joint resting on one side of its play tells offset and play apart only as far as the play.
    assert np.all(np.abs(error) <= 3 * sigma + recording["play"]), (np.degrees(error), np.degrees(sigma))
    # the bump of the recording: two static camera poses, the second from about its time
    bump_frame = int(np.ceil(recording["events"].bump[0] * RATE_HZ))
    assert [c["from_frame"] for c in summary["cameras"]][0] == 0
    assert any(abs(c["from_frame"] - bump_frame) <= 3 for c in summary["cameras"][1:])
    assert (out / "joints.png").stat().st_size > 10_000


def test_the_overlay_is_a_video_of_every_frame(recording, smoothed_video):
    out, _ = smoothed_video
    with av.open(str(out / "overlay.mp4")) as container:
        frames = sum(1 for _ in container.decode(video=0))
    assert frames == len(recording["frames"])


def test_the_rerun_view_holds_every_frame_at_its_smoothed_state(recording, smoothed_video):
    out, _ = smoothed_video
    logged = read_recording(out / "rerun.rrd")
    states = read_states(out / "states.jsonl")
    frames = range(len(recording["frames"]))
    assert set(logged["/world/camera/image"]["EncodedImage:blob"]) == set(frames)
    for name in recording["robot"].model.joint_names:
        series = logged[f"/joints/{name}/estimate"]["Scalars:scalars"]
        assert [series[k][0] for k in frames] == pytest.approx([np.degrees(s["joints"][name]) for s in states])
        j = recording["robot"].model.joint_names.index(name)
        readings = logged[f"/joints/{name}/reading"]["Scalars:scalars"]  # the readings as angles: + the offsets
        assert [readings[k][0] for k in frames] == pytest.approx(
            np.degrees(recording["readings"][:, j] + states[-1]["offsets"][name]).tolist())


def test_a_lerobot_dataset_gives_the_motor_map_and_a_copy_lerobot_reads(recording, tmp_path):
    names = recording["robot"].model.joint_names
    readings = lerobot_readings(recording["readings"])
    half = len(recording["frames"]) // 2
    root = tmp_path / "so100_pick"
    write_lerobot_dataset(root, [(recording["frames"][:half], readings[:half]),
                                 (recording["frames"][half:], readings[half:])], fps=RATE_HZ)
    out, copy = tmp_path / "smoothed", tmp_path / "so100_pick_fidex"
    run = fidex("smooth", str(root), "--camera", str(recording["camera_yaml"]), "--out", str(out),
                "--write-dataset", str(copy), "--workers", "1")
    assert run.returncode == 0, run.stderr
    assert (out / "episode_000000" / "states.jsonl").exists() and (out / "episode_000001" / "summary.json").exists()

    motor_map = json.loads((out / "motor_map.json").read_text())
    assert motor_map["schema"] == "fidex.motor_map/1"
    scales, intercepts = true_motor_map(recording["offsets"])
    assert motor_map["joints"], "some joint is mapped"
    for name, mapped in motor_map["joints"].items():
        j = names.index(name)
        truth = {"scale": scales[j], "offset_rad": intercepts[j]}
        assert np.sign(mapped["scale"]) == np.sign(scales[j]), (name, mapped, truth)
        assert abs(mapped["scale"] - scales[j]) <= 3 * mapped["scale_sigma"] + 1e-9, (name, mapped, truth)
        assert abs(mapped["offset_rad"] - intercepts[j]) <= 3 * mapped["offset_sigma_rad"] + recording["play"][j], \
            (name, mapped, truth)
    assert {"shoulder_lift", "wrist_flex"} & set(motor_map["joints"]), "a backwards joint is among the mapped"
    arm = [mapped["units"] for name, mapped in motor_map["joints"].items() if name != "gripper"]
    assert arm.count("degrees") > len(arm) / 2, motor_map  # LeRobot's degrees found, not assumed

    episodes = open_recording(str(copy))
    assert [e.name for e in episodes] == ["episode_000000", "episode_000001"]
    import pyarrow.parquet as pq
    table = pq.read_table(next((copy / "data").rglob("*.parquet")))
    fidex_state = np.array(table.column("observation.state.fidex").to_pylist())
    state = np.array(table.column("observation.state").to_pylist())
    assert fidex_state.shape == state.shape
    smoothed = np.array([[s["joints"][n] for n in names] for e in ("episode_000000", "episode_000001")
                         for s in read_states(out / e / "states.jsonl")])
    for name, mapped in motor_map["joints"].items():
        j, joint = STATE_NAMES.index(f"{name}.pos"), names.index(name)
        through_map = (smoothed[:, joint] - mapped["offset_rad"]) / mapped["scale"]
        assert np.allclose(fidex_state[:, j], through_map, atol=1e-3), name  # the column is the map's inverse
        truth_reading = (recording["truth"][:len(state), joint] - intercepts[joint]) / scales[joint]
        # A wrong column, order or sign is tens of units off; the angles' accuracy is the video tests'.
        assert np.median(np.abs(fidex_state[:, j] - truth_reading)) < 2.0, name


def test_bad_inputs_give_one_line_and_the_other_episodes_still_run(recording, video, tmp_path):
    readings = lerobot_readings(recording["readings"])
    frames = recording["frames"][:40]
    root = tmp_path / "two"
    write_lerobot_dataset(root, [(frames[:20], readings[:20]), (frames[20:40], readings[20:40])], fps=RATE_HZ,
                          version="v2.1")
    broken = sorted((root / "videos").rglob("*.mp4"))[0]
    broken.write_bytes(broken.read_bytes()[: broken.stat().st_size // 3])
    run = fidex("smooth", str(root), "--camera", str(recording["camera_yaml"]), "--out", str(tmp_path / "out"))
    assert run.returncode == 1
    failed = [line for line in run.stderr.splitlines() if line.startswith("episode_") and "failed" in line]
    assert len(failed) == 1 and "episode_000000" in failed[0] and "Traceback" not in run.stderr
    assert (tmp_path / "out" / "episode_000001" / "states.jsonl").exists()

    for args, words in ((["--episodes", "7"], "episode"), (["--video-key", "observation.images.wrist"], "wrist"),
                        (["--rerun", "rerun.rrd"], "one file")):
        run = fidex("smooth", str(root), *args, "--out", str(tmp_path / "bad"))
        assert run.returncode == 2 and "Traceback" not in run.stderr
        assert len(run.stderr.strip().splitlines()) == 1 and words in run.stderr, run.stderr
    truncated = tmp_path / "cut.mp4"
    source, _ = video
    truncated.write_bytes(source.read_bytes()[: source.stat().st_size // 2])
    run = fidex("smooth", str(truncated), "--camera", str(recording["camera_yaml"]), "--out", str(tmp_path / "cut"))
    assert run.returncode in (1, 2) and "Traceback" not in run.stderr and "cut.mp4" in run.stderr


def numbers(value) -> list[float]:
    """Every number in a JSON value, in order (strings and keys dropped)."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return []
    if isinstance(value, (int, float)):
        return [float(value)]
    items = value.values() if isinstance(value, dict) else value
    return [x for item in items for x in numbers(item)]


def test_episodes_through_a_local_ray_give_the_states_of_worker_processes(recording, tmp_path):
    readings = lerobot_readings(recording["readings"])
    length = 8
    root = tmp_path / "eight"
    write_lerobot_dataset(root, [(recording["frames"][k * length:(k + 1) * length], readings[k * length:(k + 1) * length])
                                 for k in range(8)], fps=RATE_HZ)
    outs = {}
    for name, args in (("workers", ["--workers", "2"]), ("ray", ["--ray", "auto"])):
        outs[name] = tmp_path / name
        run = fidex("smooth", str(root), "--camera", str(recording["camera_yaml"]), "--out", str(outs[name]), *args)
        assert run.returncode == 0, run.stderr
    for k in range(8):
        episode = f"episode_{k:06d}"
        by_workers, by_ray = (read_states(outs[name] / episode / "states.jsonl") for name in ("workers", "ray"))
        assert len(by_workers) == len(by_ray) == length
        for a, b in zip(by_workers, by_ray):
            timings = ("detect_ms", "solve_ms", "estimate_ms", "total_ms")
            a, b = ({key: v for key, v in s.items() if key not in timings} for s in (a, b))
            assert [s["status"] for s in (a, b)] == [a["status"]] * 2
            assert np.max(np.abs(np.subtract(numbers(a), numbers(b))), initial=0.0) <= 1e-9, episode


def test_objects_in_images_get_one_pose_per_static_stretch_in_the_states(so100, tmp_path):
    """A folder of rendered photos of the arm with the cube on its table, through `fidex smooth
    --objects cube`: every frame's state carries the cube, the batch's one pose for the stretch,
    near the truth."""
    from fidex_graph.model.objects import load_object, standing_pose
    from fidex_graph.synthetic.scenes import render_scene, sample_scene
    from fidex_graph.vision.camera import save_camera_yaml

    rng = np.random.default_rng(13)
    scene = sample_scene(so100, rng)
    cube = load_object("cube")
    truth = standing_pose(cube, so100.facts.base_p_workspace[:2] + [-0.04, 0.05], -0.9, so100.facts.mounting_plane_z)
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(8):  # the same view, fresh sensor noise each frame
        cv2.imwrite(str(folder / f"{k:03d}.png"), render_scene(so100, scene, rng, objects=[(cube, truth)]))
    save_camera_yaml(tmp_path / "camera.yaml", scene.camera)
    run = fidex("smooth", str(folder), "--camera", str(tmp_path / "camera.yaml"), "--objects", "cube",
                "--out", str(tmp_path / "out"))
    assert run.returncode == 0, run.stderr
    states = read_states(tmp_path / "out" / "states.jsonl")
    poses = [np.array(s["objects"]["cube"]["base_T_object"]) for s in states]
    assert len(poses) == 8 and all(np.allclose(p, poses[0]) for p in poses)  # one static stretch
    sigma_m = np.linalg.norm(states[0]["objects"]["cube"]["sigmas"]["translation_m"])
    assert np.linalg.norm(poses[0][:3, 3] - truth[:3, 3]) < max(0.004, 4 * sigma_m)
    bad = fidex("smooth", str(folder), "--camera", str(tmp_path / "camera.yaml"), "--objects", "marble",
                "--out", str(tmp_path / "bad"))
    assert bad.returncode == 2 and "unknown object 'marble'" in bad.stderr and bad.stderr.count("\n") == 1

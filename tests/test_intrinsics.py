"""`fidex intrinsics` on simulated ChArUco captures through a lens with known distortion: what it
recovers, what it sets aside, what it writes and what it says."""

import cv2
import numpy as np
import pytest
import yaml

from fidex_graph.vision.camera import CameraIntrinsics, load_camera_yaml
from fidex_graph.vision.charuco import DEFAULT_CHARUCO
from fidex_graph.vision.intrinsics import board_detector, detect_view, edge_blur_px, is_repeat
from fidex_graph.synthetic.charuco import board_texture, lens_canvas, render_board_view, sample_board_pose
from fidex.tools.cli import main

SIZE = (1280, 720)
K_TRUE = np.array([[905.0, 0.0, 652.3], [0.0, 900.0, 347.8], [0.0, 0.0, 1.0]])
WEBCAM = np.array([-0.30, 0.12, 0.0008, -0.0005, -0.02])
CAMERA = CameraIntrinsics(K_TRUE, WEBCAM, *SIZE)


@pytest.fixture(scope="module")
def lens():
    return lens_canvas(CAMERA), board_texture(DEFAULT_CHARUCO)


def render(lens, rng, blur=0.6, centre_px=None, pose=None):
    canvas, texture = lens
    pose = sample_board_pose(DEFAULT_CHARUCO, CAMERA, rng, centre_px=centre_px) if pose is None else pose
    return render_board_view(DEFAULT_CHARUCO, texture, pose, canvas, rng, blur_sigma_px=blur), pose


@pytest.fixture(scope="module")
def captures(lens, tmp_path_factory):
    """20 views spread over the image, 2 blurred ones and a repeat of the first, as PNG files."""
    folder = tmp_path_factory.mktemp("captures")
    rng = np.random.default_rng(3)
    paths, poses = [], []
    for k in range(20):
        image, pose = render(lens, rng)
        poses.append(pose)
        paths.append(folder / f"view{k:02d}.png")
        cv2.imwrite(str(paths[-1]), image)
    for k, pose in enumerate((poses[3], poses[10])):  # two views again, blurred as by focus: still detected
        paths.append(folder / f"blurred{k}.png")
        cv2.imwrite(str(paths[-1]), render(lens, rng, blur=1.2, pose=pose)[0])
    paths.append(folder / "repeat.png")
    cv2.imwrite(str(paths[-1]), render(lens, rng, pose=poses[0])[0])
    return folder, paths


def test_calibrates_the_lens_and_sets_aside_blur_and_repeats(captures, capsys):
    folder, paths = captures
    out = folder / "camera.yaml"
    # sharp renders read ~0.95 px of edge blur, these ~1.25 px
    assert main(["intrinsics", *map(str, paths), "--out", str(out), "--max-blur", "1.1"]) == 0
    report = capsys.readouterr()
    camera = load_camera_yaml(out)
    k = camera.camera_matrix
    assert abs(k[0, 0] / K_TRUE[0, 0] - 1) < 0.002 and abs(k[1, 1] / K_TRUE[1, 1] - 1) < 0.002
    assert np.hypot(*(k[:2, 2] - K_TRUE[:2, 2])) < 2.0
    assert (camera.width, camera.height) == SIZE
    # the lens maps pixels as the true one does, over the whole image: worst at its very corners,
    # where the distortion is extrapolated past the views (measured 0.54 px with OpenCV 5.1, 1.19 px
    # with 4.12, LeRobot's)
    grid = np.stack(np.meshgrid(np.linspace(0, 1279, 9), np.linspace(0, 719, 6)), -1).reshape(-1, 2)
    assert np.abs(camera.undistort(grid) - CAMERA.undistort(grid)).max() < 1.5
    assert "20 kept, 2 blurred, 1 repeats" in report.out
    assert "blurred: blurred0.png" in report.out and "repeat: repeat.png" in report.out
    held_out = float(report.out.split("held-out RMS ")[1].split(" px")[0].split()[-1])
    assert held_out <= 0.3


def test_writes_ros_camera_info(captures):
    folder, _ = captures
    info = yaml.safe_load((folder / "camera.camera_info.yaml").read_text())
    camera = load_camera_yaml(folder / "camera.yaml")
    assert (info["image_width"], info["image_height"]) == SIZE
    assert np.allclose(np.reshape(info["camera_matrix"]["data"], (3, 3)), camera.camera_matrix, rtol=1e-8)
    assert info["distortion_model"] in ("plumb_bob", "rational_polynomial")
    coefficients = info["distortion_coefficients"]["data"]
    assert len(coefficients) == (5 if info["distortion_model"] == "plumb_bob" else 8)
    assert np.allclose(coefficients, camera.distortion[:len(coefficients)], rtol=1e-8)
    assert np.allclose(np.reshape(info["rectification_matrix"]["data"], (3, 3)), np.eye(3))
    projection = np.reshape(info["projection_matrix"]["data"], (3, 4))
    assert np.allclose(projection[:, 3], 0) and projection[2, 2] == 1
    picture = cv2.imread(str(folder / "camera_coverage.png"))
    assert picture.shape == (SIZE[1], SIZE[0], 3)


def test_views_only_in_the_middle_ask_for_the_corners(lens, tmp_path, capsys):
    rng = np.random.default_rng(5)
    paths = []
    for k in range(8):
        centre = np.array(SIZE) / 2 + rng.uniform(-60, 60, 2)
        image, _ = render(lens, rng, centre_px=centre)
        paths.append(tmp_path / f"middle{k}.png")
        cv2.imwrite(str(paths[-1]), image)
    # far away, so the board stays in the middle of the image
    assert main(["intrinsics", *map(str, paths), "--out", str(tmp_path / "c.yaml"), "--min-shift", "0"]) == 0
    err = capsys.readouterr().err
    assert "take more views at the corners" in err and "top-left" in err


def test_a_video_is_read_every_nth_frame(lens, tmp_path, capsys):
    rng = np.random.default_rng(9)
    path = tmp_path / "sweep.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, SIZE)
    for _ in range(24):
        image, _ = render(lens, rng)
        writer.write(cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
    writer.release()
    assert main(["intrinsics", str(path), "--out", str(tmp_path / "v.yaml"), "--every", "2"]) == 0
    report = capsys.readouterr()
    assert report.err.count("sweep.avi#") == 12
    k = load_camera_yaml(tmp_path / "v.yaml").camera_matrix
    assert abs(k[0, 0] / K_TRUE[0, 0] - 1) < 0.01


@pytest.mark.parametrize("argv, message", [
    (["missing.png"], "no such file: missing.png"),
    (["--board", "squares=7"], "squares takes COLSxROWS"),
])
def test_bad_input_gives_one_line(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if argv[0] == "--board":
        argv = [*argv, str(_blank(tmp_path))]
    assert main(["intrinsics", *argv, "--out", "c.yaml"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_too_few_views_say_how_many_were_found(tmp_path, capsys):
    assert main(["intrinsics", str(_blank(tmp_path)), "--out", str(tmp_path / "c.yaml")]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "found in 0 of 1 images; at least 6 are needed" in last


def _blank(folder):
    path = folder / "blank.png"
    cv2.imwrite(str(path), np.full((720, 1280), 128, np.uint8))
    return path


def test_blur_measure_grows_with_the_blur(lens):
    """More blur reads more; the default threshold (1.5 px) passes the renders' own blur (0.6 px)
    and sets aside 2 px. Against the true sigma the measure reads low for wide blur (~0.8 of it
    at 3 px: a marker's 4 px modules never reach full contrast)."""
    rng = np.random.default_rng(1)
    image, _ = render(lens, rng, blur=0.0)
    view = detect_view(image, "v", DEFAULT_CHARUCO, board_detector(DEFAULT_CHARUCO))
    readings = [edge_blur_px(cv2.GaussianBlur(image, (0, 0), s) if s else image, view.image_points)
                for s in (0.0, 0.6, 1.0, 2.0, 3.0)]
    assert np.all(np.diff(readings) > 0), readings
    assert readings[1] < 1.5 < readings[3]
    assert readings[4] == pytest.approx(3.0, rel=0.25)


def test_a_moved_board_is_no_repeat(lens):
    rng = np.random.default_rng(2)
    detector = board_detector(DEFAULT_CHARUCO)
    first, pose = render(lens, rng)
    moved = pose.copy()
    moved[0, 3] += 0.03  # 3 cm at ~0.5 m: ~50 px
    a = detect_view(first, "a", DEFAULT_CHARUCO, detector)
    b = detect_view(render(lens, rng, pose=pose)[0], "b", DEFAULT_CHARUCO, detector)
    c = detect_view(render(lens, rng, pose=moved)[0], "c", DEFAULT_CHARUCO, detector)
    assert is_repeat(b, a, 20.0) and not is_repeat(c, a, 20.0)

"""The Rerun view, headless: estimates of rendered scenes logged to an .rrd, read back through Rerun's
own reader (tests/rerun_reader.py), and checked against the estimates and the scenes' truth."""

import json

import cv2
import numpy as np
import pytest

from fidex_graph.model.meshes import load_link_meshes
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.synthetic.scenes import render_scene, sample_scene, simulated_encoders
from fidex.service.rerun_view import RerunUnavailable, RerunView, open_recording, reprojected_corners, viewer_url
from fidex.tools import cli
from fidex.tools.estimate_command import rerun_target
from rerun_reader import read_recording

GOOD_FRAMES = 2  # then one blank image, which fails


@pytest.fixture(scope="module")
def logged(so100, tmp_path_factory):
    """Three frames (two scenes, then a blank image) logged to an .rrd, and what went in."""
    path = tmp_path_factory.mktemp("rerun") / "estimates.rrd"
    frames = []
    for index in range(GOOD_FRAMES):
        rng = np.random.default_rng([11, index])
        scene = sample_scene(so100, rng)
        image = render_scene(so100, scene, rng)
        readings = dict(zip(so100.model.joint_names, simulated_encoders(so100, scene.angles, rng)[0].tolist()))
        frames.append((scene, image, readings))
    camera = frames[0][0].camera
    blank = np.full_like(frames[0][1], 128)
    pipeline = FramePipeline(so100, camera)
    results = []
    with RerunView(so100, str(path), camera) as view:
        for index, (_, image, readings) in enumerate(frames + [(None, blank, None)]):
            result = pipeline.process(image, readings)
            view.log_frame(index, image, result.observations, result.estimate, readings, stamp_s=0.1 * index)
            results.append(result)
    return {"frames": frames, "results": results, "camera": camera, "blank": blank,
            "recording": read_recording(path), "path": path}


def matrix(column_major):
    return np.reshape(column_major, (3, 3), order="F")


def test_the_scene_is_logged_once_with_every_links_mesh(logged, so100):
    recording = logged["recording"]
    assert recording["/world"]["ViewCoordinates:xyz"][None] is not None
    for link, mesh in load_link_meshes(so100).items():
        logged_mesh = recording[f"/world/robot/{link}/mesh"]
        assert list(logged_mesh["Mesh3D:vertex_positions"]) == [None]  # static: no frame
        assert len(logged_mesh["Mesh3D:vertex_positions"][None]) == len(mesh.vertices)
        assert len(logged_mesh["Mesh3D:triangle_indices"][None]) == len(mesh.faces)
    for board in so100.spec.boards:
        strip = recording[f"/world/robot/{board.link}/board_{board.name}"]["LineStrips3D:strips"][None][0]
        assert len(strip) == 5 and np.allclose(strip[0], strip[-1])


def test_the_camera_and_every_link_are_posed_by_the_estimate(logged, so100):
    recording = logged["recording"]
    for frame, ((scene, _, _), result) in enumerate(zip(logged["frames"], logged["results"])):
        estimate = result.estimate
        camera = recording["/world/camera"]
        translation, rotation = camera["Transform3D:translation"][frame][0], matrix(camera["Transform3D:mat3x3"][frame][0])
        assert np.allclose(translation, estimate.base_T_camera[:3, 3], atol=1e-6)
        assert np.allclose(rotation, estimate.base_T_camera[:3, :3], atol=1e-6)
        assert np.linalg.norm(translation - scene.base_T_camera[:3, 3]) < 0.005  # and near the truth
        angles = np.array([estimate.joints[n] for n in so100.model.joint_names])
        true_poses = so100.model.link_poses(scene.angles)
        for link, base_T_link in so100.model.link_poses(angles).items():
            pose = recording[f"/world/robot/{link}"]
            assert np.allclose(pose["Transform3D:translation"][frame][0], base_T_link[:3, 3], atol=1e-6)
            assert np.allclose(matrix(pose["Transform3D:mat3x3"][frame][0]), base_T_link[:3, :3], atol=1e-6)
            assert np.linalg.norm(base_T_link[:3, 3] - true_poses[link][:3, 3]) < 0.005


def test_the_frustum_is_the_camera_used(logged):
    pinhole = logged["recording"]["/world/camera/image"]
    for frame in range(GOOD_FRAMES):
        assert np.allclose(matrix(pinhole["Pinhole:image_from_camera"][frame][0]), logged["camera"].camera_matrix)
        assert list(pinhole["Pinhole:resolution"][frame][0]) == [1280, 720]


def test_the_image_is_there_with_detected_and_reprojected_corners(logged, so100):
    recording = logged["recording"]
    for frame, ((_, image, _), result) in enumerate(zip(logged["frames"], logged["results"])):
        blob = np.array(recording["/world/camera/image"]["EncodedImage:blob"][frame][0], np.uint8)
        decoded = cv2.imdecode(blob, cv2.IMREAD_COLOR)
        assert decoded.shape == image.shape and np.mean(np.abs(decoded.astype(int) - image)) < 3
        detected = {i: p for o in result.observations for i, p in zip(o.marker_ids, o.pixels)
                    if i not in result.estimate.rejected_markers}
        ids = sorted(detected)
        logged_detected = np.array(recording["/world/camera/image/detected"]["Points2D:positions"][frame])
        assert np.allclose(logged_detected, np.concatenate([detected[i] for i in ids]), atol=1e-3)
        logged_reprojected = np.array(recording["/world/camera/image/reprojected"]["Points2D:positions"][frame])
        assert logged_reprojected.shape == logged_detected.shape
        # the detector puts corners ~1 px inward (docs/detector.md); the estimate models that shift
        distances = np.linalg.norm(logged_reprojected - logged_detected, axis=1)
        assert np.median(distances) < 1.5 and distances.max() < 4
        labels = recording["/world/camera/image/markers"]["LineStrips2D:labels"][frame]
        assert labels == [str(i) for i in ids]


def test_each_joint_has_its_estimate_sigma_reading_and_offset_over_time(logged, so100):
    recording = logged["recording"]
    for frame, ((_, _, readings), result) in enumerate(zip(logged["frames"], logged["results"])):
        estimate = result.estimate
        for name in so100.model.joint_names:
            series = {kind: recording[f"/joints/{name}/{kind}"].get("Scalars:scalars", {}) for kind in
                      ("estimate", "plus_sigma", "minus_sigma", "reading")}
            assert series["estimate"][frame][0] == pytest.approx(np.degrees(estimate.joints[name]))
            assert series["reading"][frame][0] == pytest.approx(np.degrees(readings[name]))
            if name in estimate.unobserved_joints:  # a sigma of radians would flatten the plot
                assert frame not in series["plus_sigma"] and frame not in series["minus_sigma"]
            else:
                sigma = np.degrees(estimate.joint_sigmas[name])
                assert series["plus_sigma"][frame][0] - series["minus_sigma"][frame][0] == pytest.approx(2 * sigma)
            offset = recording[f"/offsets/{name}/estimate"]["Scalars:scalars"][frame][0]
            assert offset == pytest.approx(np.degrees(estimate.offsets[name]))


def test_a_failed_frame_shows_its_image_and_status_and_moves_nothing(logged):
    recording, failed = logged["recording"], GOOD_FRAMES
    assert logged["results"][failed].estimate.status == "failed"
    assert failed in recording["/world/camera/image"]["EncodedImage:blob"]
    assert failed not in recording["/world/camera"]["Transform3D:translation"]
    assert recording["/status"]["TextLog:text"][failed][0].startswith("failed: ")
    assert recording["/status"]["TextLog:level"][failed] == ["ERROR"]
    assert recording["/status"]["TextLog:level"][0] in (["INFO"], ["WARN"])
    assert recording["/markers"]["Scalars:scalars"][failed] == [0.0]


def test_reprojection_of_the_truth_lands_on_the_ideal_corners(so100):
    from fidex_graph.vision.board_observation import group_by_board
    from fidex_graph.vision.detection import MarkerDetection
    from fidex_graph.solve.estimator import FrameEstimate
    from fidex_graph.synthetic.scenes import project_corners

    scene = sample_scene(so100, np.random.default_rng(5))
    truth = project_corners(so100, scene)
    observations = group_by_board(so100.spec, [MarkerDetection(i, c) for i, c in truth.items()], scene.camera)
    estimate = FrameEstimate("ok", [], joints=dict(zip(so100.model.joint_names, scene.angles)),
                             base_T_camera=scene.base_T_camera, camera_matrix=scene.camera.camera_matrix)
    predicted = reprojected_corners(so100, estimate, observations)
    assert predicted.keys() == truth.keys()
    assert max(np.abs(predicted[i] - truth[i]).max() for i in truth) < 1e-9


def test_viewer_addresses():
    assert viewer_url("127.0.0.1:9876") == "rerun+http://127.0.0.1:9876/proxy"
    assert viewer_url(":9000") == "rerun+http://127.0.0.1:9000/proxy"
    assert viewer_url("rerun+http://10.0.0.2:9876/proxy") == "rerun+http://10.0.0.2:9876/proxy"
    with pytest.raises(RerunUnavailable, match="expected FILE.rrd, HOST:PORT"):
        viewer_url("viewer")
    with pytest.raises(RerunUnavailable, match=r"no Rerun viewer at 127\.0\.0\.1:9"):
        open_recording("127.0.0.1:9")  # nothing listens on port 9 (discard) here


def test_an_image_after_a_bare_rerun_is_an_image():
    args = cli.build_parser("estimate").parse_args(["estimate", "--rerun", "photo.png", "more.png"])
    assert rerun_target(args) is None and [str(p) for p in args.images] == ["photo.png", "more.png"]
    args = cli.build_parser("estimate").parse_args(["estimate", "photo.png", "--rerun", "out.rrd"])
    assert rerun_target(args) == "out.rrd" and [str(p) for p in args.images] == ["photo.png"]


def test_fidex_estimate_records_what_it_prints(logged, tmp_path, capsys):
    _, image, _ = logged["frames"][0]
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), image)
    out = tmp_path / "run.rrd"
    assert cli.main(["estimate", str(photo), "--rerun", str(out)]) == 0
    printed = json.loads(capsys.readouterr().out)
    recording = read_recording(out)
    translation = recording["/world/camera"]["Transform3D:translation"][0][0]
    assert np.allclose(translation, np.array(printed["base_T_camera"])[:3, 3], atol=1e-6)
    assert recording["/status"]["TextLog:text"][0][0].split(":")[0] == printed["status"]


def test_a_missing_folder_or_viewer_is_one_line(tmp_path, capsys):
    photo = tmp_path / "photo.png"
    cv2.imwrite(str(photo), np.zeros((720, 1280, 3), np.uint8))
    assert cli.main(["estimate", str(photo), "--rerun", str(tmp_path / "nowhere" / "run.rrd")]) == 2
    assert capsys.readouterr().err.strip().endswith(f"no folder {tmp_path / 'nowhere'}")


def test_objects_are_drawn_where_the_estimate_puts_them(so100, tmp_path):
    from fidex_graph.model.objects import load_objects, standing_pose

    puck, cube = load_objects("puck,cube", so100)
    rng = np.random.default_rng(13)
    scene = sample_scene(so100, rng)
    placed = standing_pose(cube, so100.facts.base_p_workspace[:2] + [-0.04, 0.05], -0.9, so100.facts.mounting_plane_z)
    image = render_scene(so100, scene, rng, objects=[(cube, placed)])
    estimate = FramePipeline(so100, scene.camera, objects=(puck, cube)).process(image).estimate
    assert set(estimate.objects) == {"cube"}
    path = tmp_path / "objects.rrd"
    with RerunView(so100, str(path), scene.camera, objects=(puck, cube)) as view:
        view.log_frame(0, image, [], estimate)
    recording = read_recording(path)
    pose = recording["/world/objects/cube"]
    assert np.allclose(pose["Transform3D:translation"][0][0], estimate.objects["cube"].base_T_object[:3, 3], atol=1e-6)
    assert np.allclose(recording["/world/objects/cube/shape"]["Boxes3D:half_sizes"][None][0], [0.02] * 3)
    assert recording["/world/objects/puck/shape"]["Cylinders3D:radii"][None][0] == pytest.approx(0.028)

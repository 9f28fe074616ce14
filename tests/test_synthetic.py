"""The synthetic scene generator against ground truth it can derive on its own.

Rendering is checked twice: exactly, by the area and centroid of what `rasterize_board`
draws against the projected polygons; and end to end, through OpenCV's ArUco detector,
whose corners sit ~0.5 * sqrt(2) px inside the true ones (it traces the centres of the
marker's boundary pixels), so its raw errors are judged after removing that one shift.
"""

import cv2
import numpy as np
import pytest

from fidex_graph.synthetic import scenes
from fidex_graph.vision.projection import project
from fidex_graph.model.robots import load_robot
from fidex_graph.model.transforms import transform_points

DETECTION_SEEDS = range(6)


@pytest.fixture(scope="module")
def robot():
    return load_robot("so100")


def detect(robot, image, refinement=cv2.aruco.CORNER_REFINE_CONTOUR):
    """Marker id -> (4, 2) detected corners."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = refinement
    corners, ids, _ = cv2.aruco.ArucoDetector(robot.spec.dictionary, params).detectMarkers(image)
    return {} if ids is None else {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


def inward_offsets(detected, truth):
    """Corner offsets detected - true (M, 4, 2, px) and unit directions from each true corner to its marker's centre."""
    offsets = np.array([detected[i] - truth[i] for i in detected])
    true = np.array([truth[i] for i in detected])
    inward = true.mean(axis=1, keepdims=True) - true
    return offsets, inward / np.linalg.norm(inward, axis=2, keepdims=True)


def corner_errors(detected, truth):
    """Per-corner error norms (px) and signed shifts towards the marker centre (px)."""
    offsets, inward = inward_offsets(detected, truth)
    return np.linalg.norm(offsets, axis=2).ravel(), (offsets * inward).sum(axis=2).ravel()


def debiased_errors(detected, truth):
    """Per-corner error norms (px) after removing the image's mean inward shift."""
    offsets, inward = inward_offsets(detected, truth)
    shift = (offsets * inward).sum(axis=2).mean()
    return np.linalg.norm(offsets - shift * inward, axis=2).ravel()


def polygon_area_centroid(pixels):
    """Signed area (px^2) and area centroid (2,) of a simple polygon (N, 2)."""
    x, y = pixels[:, 0], pixels[:, 1]
    x_next, y_next = np.roll(x, -1), np.roll(y, -1)
    cross = x * y_next - x_next * y
    area = cross.sum() / 2
    return area, np.array([((x + x_next) * cross).sum(), ((y + y_next) * cross).sum()]) / (6 * area)


def ink_area_centroid(board, camera_T_board, camera, dictionary):
    """Area (px^2) and centroid (2,) of the board's black modules, projected one module square at a time."""
    modules = dictionary.markerSize + 2
    module = board.marker_length / modules
    total, moment = 0.0, np.zeros(2)
    for marker_id, board_p_corners in zip(board.ids, board.marker_corners()):
        bits = cv2.aruco.generateImageMarker(dictionary, marker_id, modules, borderBits=1)
        left, top = board_p_corners[0, :2]
        for row, col in zip(*np.nonzero(bits == 0)):
            x, y = left + col * module, top - row * module
            square = np.array([[x, y, 0], [x + module, y, 0], [x + module, y - module, 0], [x, y - module, 0]])
            pixels = project(camera.camera_matrix, transform_points(camera_T_board, square))
            area, centroid = polygon_area_centroid(pixels)
            total += abs(area)
            moment += abs(area) * centroid
    return total, moment / total


def raster_area_centroid(values, raster):
    """Sum (px^2) and weighted centroid (2,) of a raster's per-pixel fractions, in image pixels."""
    rows, cols = np.mgrid[0:values.shape[0], 0:values.shape[1]]
    total = values.sum()
    return total, np.array([(values * (cols + raster.u0)).sum(), (values * (rows + raster.v0)).sum()]) / total


def test_sampling_and_rendering_are_deterministic(robot):
    def scene_and_image(seed):
        rng = np.random.default_rng(seed)
        scene = scenes.sample_scene(robot, rng)
        return scene, scenes.render_scene(robot, scene, rng)

    (scene_a, image_a), (scene_b, image_b) = scene_and_image(7), scene_and_image(7)
    np.testing.assert_array_equal(scene_a.angles, scene_b.angles)
    np.testing.assert_array_equal(scene_a.base_T_camera, scene_b.base_T_camera)
    np.testing.assert_array_equal(image_a, image_b)
    _, image_c = scene_and_image(8)
    assert not np.array_equal(image_a, image_c)


def test_image_format(robot):
    rng = np.random.default_rng(0)
    scene = scenes.sample_scene(robot, rng)
    image = scenes.render_scene(robot, scene, rng)
    assert image.shape == (720, 1280, 3) and image.dtype == np.uint8


def test_rasterized_boards_land_on_their_projection(robot):
    """Ink and cut-square area and centroid match the projected geometry: no half-pixel slips."""
    dictionary = robot.spec.dictionary
    checked = 0
    for seed in range(3):
        scene = scenes.sample_scene(robot, np.random.default_rng(seed))
        for board in robot.spec.boards:
            camera_T_board = scenes.camera_T_boards(robot, scene)[board.name]
            outline = project(scene.camera.camera_matrix,
                                        transform_points(camera_T_board, board.outline_corners()))
            image_size = np.array([scene.camera.width, scene.camera.height])
            if not scenes.faces_camera(camera_T_board) or np.any(outline < 0) or np.any(outline > image_size - 1):
                continue  # the analytic areas below assume nothing is clipped by the image border
            raster = scenes.rasterize_board(board, camera_T_board, scene.camera, dictionary, 4)
            outline_area, outline_centroid = polygon_area_centroid(outline)
            area, centroid = raster_area_centroid(raster.coverage, raster)
            assert area == pytest.approx(abs(outline_area), rel=1e-3)
            np.testing.assert_allclose(centroid, outline_centroid, atol=0.01)
            ink_area, ink_centroid = ink_area_centroid(board, camera_T_board, scene.camera, dictionary)
            area, centroid = raster_area_centroid(raster.coverage - raster.paper, raster)
            assert area == pytest.approx(ink_area, rel=3e-3)
            np.testing.assert_allclose(centroid, ink_centroid, atol=0.04)
            checked += 1
    assert checked >= 10


def test_detections_match_projected_corners(robot):
    """Only true ids, most markers found, corners off by the detector's inward bias and little else."""
    found, expected, errors, shifts = 0, 0, [], []
    for seed in DETECTION_SEEDS:
        rng = np.random.default_rng(seed)
        scene = scenes.sample_scene(robot, rng)
        truth = scenes.project_corners(robot, scene)
        detected = detect(robot, scenes.render_scene(robot, scene, rng))
        assert set(detected) <= set(truth)
        found, expected = found + len(detected), expected + len(truth)
        error, shift = corner_errors(detected, truth)
        errors.append(error)
        shifts.append(shift)
    assert found >= 0.5 * expected
    assert np.median(np.concatenate(errors)) < 1.0
    assert 0.4 < np.mean(np.concatenate(shifts)) < 1.1


def test_clean_render_agrees_after_removing_the_detector_bias(robot):
    """Without blur and noise, what is left after one inward shift per image is the detector's own scatter."""
    raw, debiased = [], []
    for seed in DETECTION_SEEDS:
        rng = np.random.default_rng(seed)
        scene = scenes.sample_scene(robot, rng)
        truth = scenes.project_corners(robot, scene)
        detected = detect(robot, scenes.render_scene(robot, scene, rng, blur_sigma_px=0.0, noise_std=0.0))
        assert set(detected) <= set(truth)
        raw.append(corner_errors(detected, truth)[0])
        debiased.append(debiased_errors(detected, truth))
    assert np.median(np.concatenate(raw)) < 0.9
    assert np.median(np.concatenate(debiased)) < 0.3


def test_hidden_boards_are_not_detected(robot):
    hidden = ("base", "lower_arm", "gripper")
    hidden_ids = {i for name in hidden for i in robot.spec.board(name).ids}
    for seed in range(3):
        rng = np.random.default_rng(seed)
        scene = scenes.sample_scene(robot, rng, hidden_boards=hidden)
        assert not hidden_ids & set(scenes.project_corners(robot, scene))
        assert not hidden_ids & set(detect(robot, scenes.render_scene(robot, scene, rng)))


def test_unknown_hidden_board_is_refused(robot):
    with pytest.raises(scenes.SceneError, match="elbow"):
        scenes.sample_scene(robot, np.random.default_rng(0), hidden_boards=("elbow",))


def look_at_geometry(robot, scene):
    """Along-axis distance (m) and off-axis miss (m) of the nominal look-at point, and elevation (deg)."""
    eye, forward = scene.base_T_camera[:3, 3], scene.base_T_camera[:3, 2]
    to_target = robot.facts.base_p_workspace - eye
    along = to_target @ forward
    miss = np.linalg.norm(to_target - along * forward)
    return along, miss, np.degrees(np.arcsin(-forward[2]))


@pytest.mark.parametrize("upside_down", [False, True])
def test_sampled_scenes_are_in_range(robot, upside_down):
    jitter = scenes.LOOK_AT_JITTER_M * np.sqrt(3)
    world_T_base = scenes.world_T_base(upside_down)
    for seed in range(50):
        scene = scenes.sample_scene(robot, np.random.default_rng(seed), upside_down=upside_down)
        assert len(scenes.facing_boards(robot, scene)) >= 3
        along, miss, elevation = look_at_geometry(robot, scene)
        assert 0.45 - jitter <= along <= 0.8 + jitter
        assert miss <= jitter
        assert 30.0 - 1e-9 <= elevation <= 65.0 + 1e-9  # seen from the arm's side of its mount
        assert scenes.is_above_mount(robot, scene.angles)
        assert np.all(robot.model.lower <= scene.angles) and np.all(scene.angles <= robot.model.upper)
        world_R_camera = world_T_base[:3, :3] @ scene.base_T_camera[:3, :3]
        assert world_R_camera[2, 1] < 0  # image down is world down
        assert abs(world_R_camera[2, 0]) <= np.sin(np.radians(scenes.ROLL_JITTER_DEG)) + 1e-9


def test_upside_down_arm_hangs_below_its_mount(robot):
    scene = scenes.sample_scene(robot, np.random.default_rng(3), upside_down=True)
    world_T_base = scenes.world_T_base(True)
    poses = robot.model.link_poses(scene.angles)
    world_z = [(world_T_base @ pose)[2, 3] for link, pose in poses.items() if link != robot.model.root]
    assert max(world_z) < 0.0


def test_upside_down_image_is_the_upright_image_turned_over(robot):
    """A ceiling mount only turns the camera half a revolution about its axis, relative to the arm."""
    upright = scenes.sample_scene(robot, np.random.default_rng(4))
    flipped = scenes.sample_scene(robot, np.random.default_rng(4), upside_down=True)
    centre = upright.camera.camera_matrix[:2, 2]
    truth_upright = scenes.project_corners(robot, upright)
    truth_flipped = scenes.project_corners(robot, flipped)
    assert set(truth_upright) == set(truth_flipped)
    for marker_id, corners in truth_upright.items():
        np.testing.assert_allclose(truth_flipped[marker_id], 2 * centre - corners, atol=1e-6)


def test_project_corners_follow_the_pinhole_convention(robot):
    scene = scenes.sample_scene(robot, np.random.default_rng(5))
    camera_T_boards = scenes.camera_T_boards(robot, scene)
    k = scene.camera.camera_matrix
    for marker_id, pixels in scenes.project_corners(robot, scene).items():
        board_index, marker_index = robot.spec.marker_lookup()[marker_id]
        board = robot.spec.boards[board_index]
        camera_p = transform_points(camera_T_boards[board.name], board.marker_corners()[marker_index])
        np.testing.assert_allclose(pixels[:, 0], k[0, 0] * camera_p[:, 0] / camera_p[:, 2] + k[0, 2])
        np.testing.assert_allclose(pixels[:, 1], k[1, 1] * camera_p[:, 1] / camera_p[:, 2] + k[1, 2])
        assert np.all(pixels >= -0.5) and np.all(pixels <= [scene.camera.width - 0.5, scene.camera.height - 0.5])

"""Guided detection against what can be derived: projected corners (with and without lens
distortion, against cv2.projectPoints), and rendered scenes whose true corners are known.

The hard scene is far (0.7-0.8 m: markers of ~12-16 px) and rendered with blur 1.0 px and
noise 4, where the first pass finds about a third of the markers. How many more the guided
pass finds there (`MIN_GUIDED` below) is a regression guard a little under what it found
when this was written (22 of the 63 missed); the places, ids and corner shifts are derived.
"""

import cv2
import numpy as np
import pytest

from fidex_graph.synthetic import scenes
from fidex_graph.vision.board_visibility import MAX_FACING_ANGLE_DEG, cos_view_angle, faces_camera
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.detection import MarkerDetection, detect_markers, make_detector
from fidex_graph.vision.guided_detection import (EDGE_MARGIN_PX, GUIDED_MAX_VIEW_ANGLE_DEG, GuidedSettings,
                                                 _near_prediction, expected_markers, guided_detect)
from fidex_graph.model.transforms import invert

MIN_GUIDED = 15
DISTORTED = CameraIntrinsics(np.array([[900.0, 0.0, 640.3], [0.0, 905.0, 358.9], [0.0, 0.0, 1.0]]),
                             np.array([-0.28, 0.11, 0.0012, -0.0008, -0.02]), 1280, 720)


def expect(robot, scene, **options):
    return expected_markers(robot.spec, robot.model, scene.camera, scene.base_T_camera, scene.angles, **options)


@pytest.fixture(scope="module")
def hard(so100):
    """A far, blurred, noisy scene: (scene, image, true corners, first-pass detections)."""
    rng = np.random.default_rng(0)
    scene = scenes.sample_scene(so100, rng, distance_range=(0.7, 0.8))
    image = scenes.render_scene(so100, scene, rng, blur_sigma_px=1.0, noise_std=4.0)
    detector = make_detector(so100.spec)
    return scene, image, scenes.project_corners(so100, scene), detector, detect_markers(detector, image)


def inward_shift(detections, truth):
    """Mean signed shift (px) of detected corners towards their marker's centre."""
    shifts = []
    for d in detections:
        towards = truth[d.marker_id].mean(axis=0) - truth[d.marker_id]
        shifts.append(np.sum((d.corners - truth[d.marker_id]) * towards / np.linalg.norm(towards, axis=1,
                                                                                            keepdims=True), axis=1))
    return float(np.mean(shifts))


# ---------------------------------------------------------------- predictions


def test_expected_markers_are_the_projected_corners_on_a_pinhole_camera(so100):
    for seed in range(5):
        scene = scenes.sample_scene(so100, np.random.default_rng(seed))
        expected = expect(so100, scene, max_view_angle_deg=MAX_FACING_ANGLE_DEG, margin_px=0.0)
        truth = scenes.project_corners(so100, scene)
        assert set(expected) == set(truth) and truth
        for marker_id, corners in truth.items():
            np.testing.assert_allclose(expected[marker_id], corners, atol=1e-9)


def test_expected_markers_project_through_the_lens_distortion(so100):
    checked = 0
    for seed in range(5):
        scene = scenes.sample_scene(so100, np.random.default_rng(seed), DISTORTED)
        expected = expect(so100, scene)
        camera_T_base = invert(scene.base_T_camera)
        poses = so100.model.link_poses(scene.angles)
        wanted = set()
        for board in so100.spec.boards:
            camera_T_board = camera_T_base @ poses[board.link] @ board.link_T_board
            rvec, _ = cv2.Rodrigues(camera_T_board[:3, :3])
            for marker_id, board_p in zip(board.ids, board.marker_corners()):
                pixels, _ = cv2.projectPoints(board_p, rvec, camera_T_board[:3, 3], DISTORTED.camera_matrix,
                                              DISTORTED.distortion)
                pixels = pixels.reshape(4, 2)
                in_front = np.all((camera_T_board[:3, :3] @ board_p.T)[2] + camera_T_board[2, 3] > 0)
                inside = np.all((pixels >= EDGE_MARGIN_PX - 0.5)
                                & (pixels <= np.array([1280, 720]) - 0.5 - EDGE_MARGIN_PX))
                if in_front and inside and faces_camera(camera_T_board, GUIDED_MAX_VIEW_ANGLE_DEG):
                    wanted.add(marker_id)
                    np.testing.assert_allclose(expected[marker_id], pixels, atol=1e-6)
                    checked += 1
        assert set(expected) == wanted
    assert checked > 100
    # The distortion matters at these corners: the pinhole projection is pixels away from it.
    pinhole = expect(so100, scenes.Scene(scene.angles, scene.base_T_camera,
                                            CameraIntrinsics(DISTORTED.camera_matrix, np.zeros(0), 1280, 720)))
    shared = set(pinhole) & set(expected)
    assert max(np.abs(pinhole[i] - expected[i]).max() for i in shared) > 2.0


def test_boards_turned_too_far_from_the_camera_are_not_expected(so100):
    for seed in range(10):
        scene = scenes.sample_scene(so100, np.random.default_rng(seed))
        poses = scenes.camera_T_boards(so100, scene)
        expected = set(expect(so100, scene, max_view_angle_deg=60.0))
        for board in so100.spec.boards:
            turned = np.degrees(np.arccos(cos_view_angle(poses[board.name])))
            if turned >= 60.0:
                assert not expected & set(board.ids), board.name


# ---------------------------------------------------------------- searching


def test_the_guided_pass_finds_missed_markers_at_their_true_corners(so100, hard):
    scene, image, truth, detector, first = hard
    guided = guided_detect(detector, image, expect(so100, scene), first)
    ids = [d.marker_id for d in guided]
    assert len(ids) == len(set(ids))
    assert set(ids) <= set(truth) - {d.marker_id for d in first}
    assert len(ids) >= MIN_GUIDED
    for d in guided:
        assert np.linalg.norm(d.corners - truth[d.marker_id], axis=1).max() < 2.5  # ~1 px inward bias + noise
    # Guided corners are moved onto the first pass's inward shift, so one shift per image fits both.
    refined = [d for d in guided if not d.recovered]
    assert abs(inward_shift(refined, truth) - inward_shift(first, truth)) < 0.25


def test_grey_and_bgr_images_give_the_same_guided_markers(so100, hard):
    scene, image, truth, detector, first = hard
    expected = expect(so100, scene)
    bgr = guided_detect(detector, image, expected, first)
    grey = guided_detect(detector, cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), expected, first)
    assert [d.marker_id for d in bgr] == [d.marker_id for d in grey]
    for a, b in zip(bgr, grey):
        np.testing.assert_allclose(a.corners, b.corners)


def test_only_expected_ids_come_back(so100, hard):
    scene, image, truth, detector, first = hard
    expected = expect(so100, scene)
    everything = {d.marker_id for d in guided_detect(detector, image, expected, first)}
    half = {i: c for i, c in expected.items() if i % 2 == 0}
    some = {d.marker_id for d in guided_detect(detector, image, half, first)}
    assert some <= set(half) and some
    assert some <= everything
    assert guided_detect(detector, image, {}, first) == []


def test_a_prediction_far_off_finds_nothing(so100, hard):
    scene, image, truth, detector, first = hard
    far = {i: c + (80.0, 50.0) for i, c in expect(so100, scene).items()}
    assert guided_detect(detector, image, far, []) == []


def test_a_prediction_one_marker_off_takes_no_neighbour(so100, hard):
    """Each board's predictions moved by one marker pitch: the neighbour sits where a marker was
    expected, and is not taken for it."""
    scene, image, truth, detector, first = hard
    expected = expect(so100, scene)
    moved = {}
    for board in so100.spec.boards:
        for row in range(board.rows):
            ids = board.ids[row * board.cols:(row + 1) * board.cols]
            for left, right in zip(ids[:-1], ids[1:]):
                if left in expected and right in expected:
                    moved[left] = expected[right]  # predict `left` where `right` is
    assert len(moved) > 20
    assert guided_detect(detector, image, moved, []) == []


def test_found_markers_pull_their_board_back_to_where_it_is(so100, hard):
    """Predictions 14 px off, more than any tolerance here (half a side; sides are under 28 px):
    alone they find nothing, but on boards with first-pass markers the offset of those markers
    moves the predictions back, and what is found is at the true place."""
    scene, image, truth, detector, first = hard
    expected = expect(so100, scene)
    assert max(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1).mean() for c in expected.values()) < 28.0
    shifted = {i: c + (12.0, -8.0) for i, c in expected.items()}
    assert guided_detect(detector, image, shifted, []) == []
    guided = guided_detect(detector, image, shifted, first)
    assert guided
    lookup = so100.spec.marker_lookup()
    assert {lookup[d.marker_id][0] for d in guided} <= {lookup[d.marker_id][0] for d in first}
    for d in guided:
        assert np.linalg.norm(d.corners - truth[d.marker_id], axis=1).max() < 2.5


def test_nothing_found_before_still_allows_a_search(so100, hard):
    """Without first-pass markers there is no shift to match and no board to follow: the guided
    pass still finds markers at their places."""
    scene, image, truth, detector, first = hard
    guided = guided_detect(detector, image, expect(so100, scene), [])
    assert len(guided) > len(first)
    for d in guided:
        assert np.linalg.norm(d.corners - truth[d.marker_id], axis=1).max() < 2.5


def test_an_id_already_found_is_never_returned_again(so100, hard):
    scene, image, truth, detector, first = hard
    expected = expect(so100, scene)
    fake_found = [MarkerDetection(i, c) for i, c in expected.items()]
    assert guided_detect(detector, image, expected, fake_found) == []


def test_without_a_found_marker_in_any_crop_the_shift_is_matched_on_another(so100, hard):
    """Boards searched have no first-pass markers: the gap between the two detectors' inward
    shifts is then measured on a first-pass marker elsewhere in the image."""
    scene, image, truth, detector, first = hard
    lookup = so100.spec.marker_lookup()
    anchor_board = lookup[first[0].marker_id][0]
    found = [d for d in first if lookup[d.marker_id][0] == anchor_board]
    elsewhere = {i: c for i, c in expect(so100, scene).items() if lookup[i][0] != anchor_board}
    guided = [d for d in guided_detect(detector, image, elsewhere, found) if not d.recovered]
    assert len(guided) >= 10
    assert abs(inward_shift(guided, truth) - inward_shift(first, truth)) < 0.25


def test_an_oblique_marker_keeps_its_neighbour_out_even_across_its_short_sides():
    """Seen 75 deg off face-on a marker is a sliver: its neighbour across the short sides is closer
    in the image than half the marker's mean side, yet must not pass for it."""
    marker = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 5.0], [0.0, 5.0]])  # 20 px wide, 5 px tall
    neighbour_below = marker + (0.0, 5.5)  # one pitch (1.1 sides) down
    assert np.linalg.norm(neighbour_below - marker, axis=1).max() < 0.5 * 12.5  # a distance gate would pass it
    assert not _near_prediction(neighbour_below, marker, 0.5)
    assert not _near_prediction(marker + (22.0, 0.0), marker, 0.5)
    assert not _near_prediction(np.roll(marker, 1, axis=0), marker, 0.5)  # a quarter turn
    assert _near_prediction(marker + (9.0, 2.0), marker, 0.5)  # under half a side along each


def test_settings_refuse_a_tolerance_that_would_let_a_neighbour_pass():
    with pytest.raises(ValueError, match="neighbour"):
        GuidedSettings(max_corner_offset=0.6)
    with pytest.raises(ValueError, match="no attribute"):
        GuidedSettings(parameters={"adaptiveThreshConstnat": 5})

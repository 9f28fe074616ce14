"""Several cameras in one estimate, against the ground truth of corner-level scenes seen from a ring of cameras."""

import numpy as np
import pytest
from corner_scenes import corner_views
from test_sim_world_service import SIZE, WorldThread
from zenoh_helpers import Inbox, validate

from fidex_graph.model.transforms import invert, rotation_angle
from fidex_graph.solve.cameras import CameraView
from fidex_graph.solve.estimator import FAILED, OK, estimate_frame, estimate_views
from fidex_graph.solve.pipeline import FrameResult
from fidex_graph.solve.report import frame_json
from fidex_graph.synthetic.scenes import camera_azimuth_deg, sample_camera_ring, sample_scene
from fidex.service import protocol
from fidex.service.protocol import CameraInfoMessage, ImageHeader, SimTruthMessage

DISTAL = ("wrist", "gripper", "jaw")  # boards the first camera is made blind to


def _links(views, k):
    return {o.board.link for o in views.views[k].observations}


def _complementary(robot, seed, **kwargs):
    """A seeded instant where camera 0 sees the base but none of the distal boards and camera 1 sees
    the wrist's and the gripper's; None when the seed gives none."""
    views = corner_views(robot, seed, 2, hidden=(DISTAL,), **kwargs)
    return views if robot.model.root in _links(views, 0) and {"wrist", "gripper"} <= _links(views, 1) else None


def _complementary_seeds(robot, count, **kwargs):
    found = []
    for seed in range(400):
        if len(found) < count and (views := _complementary(robot, seed, **kwargs)) is not None:
            found.append(views)
    assert len(found) == count, "too few complementary instants in 400 seeds"
    return found


def _camera_errors(estimate, views):
    """(translation m, rotation rad) per camera against the truth."""
    return [(np.linalg.norm(estimate.cameras[v.name].base_T_camera[:3, 3] - s.base_T_camera[:3, 3]),
             rotation_angle(invert(estimate.cameras[v.name].base_T_camera) @ s.base_T_camera))
            for v, s in zip(views.views, views.scenes)]


def test_two_cameras_recover_what_neither_sees_alone_noise_free(so100):
    views = _complementary_seeds(so100, 1, offset_scale_rad=0.0)[0]
    alone = estimate_frame(so100.model, views.views[0].observations, views.views[0].camera, views.views[0].image_size)
    assert alone.unobserved_joints, "the first camera alone should leave the distal joints unobserved"
    estimate = estimate_views(so100.model, views.views)
    assert estimate.status == OK, estimate.reasons
    truth = views.scenes[0].angles
    np.testing.assert_allclose([estimate.joints[n] for n in so100.model.joint_names], truth, atol=1e-6)
    for translation_m, rotation_rad in _camera_errors(estimate, views):
        assert translation_m < 1e-6 and rotation_rad < 1e-6
    np.testing.assert_allclose(estimate.base_T_camera, estimate.cameras["cam0"].base_T_camera)


def test_noisy_two_camera_errors_agree_with_reported_sigmas(so100):
    """Over seeded complementary instants, joint and camera errors normalised by their sigmas look like unit Gaussians."""
    z_joints, z_cameras = [], []
    for views in _complementary_seeds(so100, 12, noise_px=0.5):
        estimate = estimate_views(so100.model, views.views, views.encoders)
        assert estimate.status != FAILED, estimate.reasons
        assert set(estimate.unobserved_joints) <= {"gripper"}  # the wrist from camera 1; the jaw is seldom seen
        names = [n for n in so100.model.joint_names if n not in estimate.unobserved_joints]
        truth = dict(zip(so100.model.joint_names, views.scenes[0].angles))
        z_joints += [(estimate.joints[n] - truth[n]) / estimate.joint_sigmas[n] for n in names]
        for view, scene in zip(views.views, views.scenes):
            camera = estimate.cameras[view.name]
            error = camera.base_T_camera[:3, 3] - scene.base_T_camera[:3, 3]
            # the translation sigmas are in the camera frame (right perturbation): rotate the error there
            z_cameras += list((camera.base_T_camera[:3, :3].T @ error) / camera.sigmas[1])
    for z in (np.array(z_joints), np.array(z_cameras)):
        assert 0.5 < np.sqrt(np.mean(z**2)) < 1.6, np.sqrt(np.mean(z**2))
        assert np.mean(np.abs(z) < 3) > 0.9


def test_a_camera_that_cannot_be_solved_alone_is_placed_against_the_others_joints(so100):
    """Camera 1 sees only the gripper's board: alone (no readings) it cannot tell itself from the
    joints; beside camera 0, which places the gripper, its pose is found exactly."""
    others = tuple(board.name for board in so100.spec.boards if board.name != "gripper")
    for seed in range(400):
        views = corner_views(so100, seed, 2, hidden=((), others), offset_scale_rad=0.0)
        if "gripper" in _links(views, 0) and _links(views, 1) == {"gripper"}:
            break
    else:
        pytest.fail("no instant where camera 1 sees the gripper's board alone")
    second = views.views[1]
    alone = estimate_frame(so100.model, second.observations, second.camera, second.image_size)
    assert alone.status == FAILED and "only one link seen" in alone.reasons[0]
    estimate = estimate_views(so100.model, views.views)
    assert set(estimate.cameras) == {"cam0", "cam1"}
    translation_m, rotation_rad = _camera_errors(estimate, views)[1]
    assert translation_m < 1e-6 and rotation_rad < 1e-6


def test_one_camera_through_estimate_views_matches_estimate_frame(so100):
    views = corner_views(so100, 3, 1, noise_px=0.3)
    view = views.views[0]
    alone = estimate_frame(so100.model, view.observations, view.camera, view.image_size, views.encoders)
    through = estimate_views(so100.model, [view], views.encoders)
    assert alone.cameras == {} and set(through.cameras) == {"cam0"}
    np.testing.assert_allclose([through.joints[n] for n in so100.model.joint_names],
                               [alone.joints[n] for n in so100.model.joint_names], atol=1e-6)
    np.testing.assert_allclose(through.base_T_camera, alone.base_T_camera, atol=1e-6)
    assert "cameras" not in frame_json("one.png", "so100", FrameResult(alone, 0, 0.0, 0.0))


def test_the_json_names_each_camera_and_a_blind_one_is_said(so100):
    views = _complementary_seeds(so100, 1, noise_px=0.3)[0]
    blind = CameraView("blind", [], views.views[0].camera, views.views[0].image_size)
    estimate = estimate_views(so100.model, views.views + [blind], views.encoders)
    assert "camera blind: no boards detected" in estimate.reasons
    out = frame_json("instant", "so100", FrameResult(estimate, 0, 0.0, 0.0))
    assert set(out["cameras"]) == {"cam0", "cam1"}
    for name, entry in out["cameras"].items():
        assert np.shape(entry["base_T_camera"]) == (4, 4) and len(entry["camera_sigmas"]["translation_m"]) == 3
        assert entry["boards"] == [o.board.name for o in views.views[int(name[-1])].observations]


def test_an_uncalibrated_second_camera_gets_its_focal_length(so100):
    views = _complementary_seeds(so100, 1, noise_px=0.2)[0]
    second = views.views[1]
    uncalibrated = [views.views[0], CameraView(second.name, second.observations, None, second.image_size)]
    estimate = estimate_views(so100.model, uncalibrated, views.encoders)
    focal = estimate.cameras["cam1"].camera_matrix[0, 0]
    assert abs(focal - second.camera.camera_matrix[0, 0]) < 4 * estimate.cameras["cam1"].focal_sigma_px + 1e-9
    assert estimate.cameras["cam0"].focal_sigma_px is None


def test_no_camera_solvable_alone_fails_with_each_cameras_reason(so100):
    view = corner_views(so100, 0, 1).views[0]
    blind = [CameraView("a", [], view.camera, view.image_size), CameraView("b", [], view.camera, view.image_size)]
    estimate = estimate_views(so100.model, blind)
    assert estimate.status == FAILED
    assert estimate.reasons == ["camera a: no boards detected", "camera b: no boards detected"]


def test_camera_names_must_be_distinct(so100):
    view = corner_views(so100, 0, 1).views[0]
    with pytest.raises(ValueError, match="distinct names"):
        estimate_views(so100.model, [view, view])


def test_a_camera_ring_spreads_in_azimuth(so100):
    rng = np.random.default_rng(5)
    first = sample_scene(so100, rng).base_T_camera
    ring = sample_camera_ring(so100, rng, first, 3)
    azimuths = [camera_azimuth_deg(so100, pose) for pose in ring]
    np.testing.assert_allclose(ring[0], first)
    steps = sorted(abs((b - azimuths[0] + 180) % 360 - 180) for b in azimuths[1:])
    # the look-at jitter moves a camera's azimuth about the workspace centre by a few degrees
    np.testing.assert_allclose(steps, [90, 90], atol=8)
    for pose in ring:  # every camera looks towards the arm
        towards = so100.facts.base_p_workspace - pose[:3, 3]
        assert pose[:3, 2] @ towards / np.linalg.norm(towards) > 0.99


@pytest.mark.integration
def test_the_sim_publishes_each_of_several_cameras_on_its_own_keys(so100, peers):
    service_side, client = peers
    world = WorldThread(so100, service_side, cameras=2)
    try:
        inboxes = {name: Inbox() for name in ("cam0", "cam1")}
        subscribers = [client.declare_subscriber(protocol.camera_image_key("so100", name), inbox)
                       for name, inbox in inboxes.items()]
        frames = {name: inbox.wait_for(1)[0] for name, inbox in inboxes.items()}
        for subscriber in subscribers:
            subscriber.undeclare()
        images = {}
        for name, sample in frames.items():
            header = ImageHeader.from_json(sample.attachment.to_bytes())
            images[name] = header.image(sample.payload.to_bytes())
            reply = list(client.get(protocol.camera_info_key("so100", name), timeout=5))[0].ok
            assert (validate(reply, CameraInfoMessage).width, images[name].shape[0]) == (SIZE[0], SIZE[1])
        assert not np.array_equal(images["cam0"], images["cam1"])  # two viewpoints, not one image twice
        assert list(client.get(protocol.camera_info_key("so100"), timeout=2)) == []  # no unnamed camera
        truth = validate(list(client.get(protocol.sim_truth_key("so100"), timeout=5))[0].ok, SimTruthMessage)
        assert set(truth.base_T_cameras) == {"cam0", "cam1"}
        np.testing.assert_allclose(truth.base_T_camera, truth.base_T_cameras["cam0"])
        np.testing.assert_allclose(truth.base_T_cameras["cam1"], world.cameras["cam1"])
        tokens = {str(reply.ok.key_expr) for reply in client.liveliness().get(protocol.alive_pattern("so100"), timeout=2)}
        assert {"fidex/so100/alive/camera-cam0", "fidex/so100/alive/camera-cam1"} <= tokens
    finally:
        world.close()


@pytest.mark.parametrize("count", ["0", "-2"])
def test_fidex_sim_says_in_one_line_that_it_needs_a_camera(count, capsys):
    from fidex.tools.cli import main

    assert main(["sim", "--cameras", count]) == 2
    err = capsys.readouterr().err
    assert err == f"fidex sim: --cameras must be 1 or more, not {count}\n"

"""The per-frame estimator against ground truth from synthetic corner-level scenes."""

import numpy as np
import pytest
from corner_scenes import angle_errors, camera_error_m, corner_frame, frame_where, sees_every_link

from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.solve.estimator import DEGRADED, FAILED, OK, estimate_frame
from fidex_graph.model.transforms import rotation_angle, invert

SIZE = (1280, 720)


def solve(robot, frame, encoders=False, camera="given", **config):
    camera = frame.scene.camera if camera == "given" else camera
    return estimate_frame(robot.model, frame.observations, camera, SIZE,
                          frame.encoders if encoders else None, EstimatorConfig(**config))


@pytest.mark.parametrize("formulation", ["corners", "pose_priors"])
@pytest.mark.parametrize("encoders", [False, True])
def test_noise_free_scene_is_recovered_exactly(so100, formulation, encoders):
    # Zero true offsets: the offset prior (mean 0) then agrees with the truth and biases nothing.
    frame = frame_where(so100, sees_every_link, offset_scale_rad=0.0)
    estimate = solve(so100, frame, encoders, formulation=formulation)
    assert estimate.status == OK, estimate.reasons
    np.testing.assert_allclose(angle_errors(estimate, frame.scene, so100.model.joint_names), 0, atol=1e-6)
    assert camera_error_m(estimate, frame.scene) < 1e-6
    assert rotation_angle(invert(estimate.base_T_camera) @ frame.scene.base_T_camera) < 1e-6
    if encoders:
        offsets = np.array([estimate.offsets[n] for n in so100.model.joint_names])
        np.testing.assert_allclose(offsets, frame.true_offsets, atol=1e-6)


@pytest.mark.parametrize("formulation", ["corners", "pose_priors"])
def test_noisy_errors_agree_with_reported_sigmas(so100, formulation):
    """Normalised joint and camera errors over many seeds look like unit Gaussians."""
    noise_px = 0.5
    z_joints, z_camera, z_offsets = [], [], []
    for seed in range(40):
        frame = corner_frame(so100, seed, noise_px=noise_px, encoder_noise_rad=0.01)
        estimate = solve(so100, frame, encoders=True, formulation=formulation, marker_corner_sigma_px=noise_px,
                         model_corner_shift=False)
        assert estimate.status in (OK, DEGRADED)
        errors = angle_errors(estimate, frame.scene, so100.model.joint_names)
        sigmas = np.array([estimate.joint_sigmas[n] for n in so100.model.joint_names])
        z_joints += (errors / sigmas).tolist()
        position_error = estimate.base_T_camera[:3, 3] - frame.scene.base_T_camera[:3, 3]
        # The covariance's translation block is in the camera frame (right perturbation).
        camera_frame_error = estimate.base_T_camera[:3, :3].T @ position_error
        z_camera += (camera_frame_error / np.sqrt(np.diag(estimate.camera_covariance)[3:])).tolist()
        offset_errors = np.array([estimate.offsets[n] for n in so100.model.joint_names]) - frame.true_offsets
        z_offsets += (offset_errors / np.array([estimate.offset_sigmas[n] for n in so100.model.joint_names])).tolist()
    z_joints, z_camera, z_offsets = np.array(z_joints), np.array(z_camera), np.array(z_offsets)
    assert 0.6 < np.sqrt(np.mean(z_offsets**2)) < 1.3
    assert 0.75 < np.sqrt(np.mean(z_joints**2)) < 1.3
    assert np.mean(np.abs(z_joints) < 3) > 0.97
    assert 0.7 < np.sqrt(np.mean(z_camera**2)) < 1.4


def test_unobserved_joints_fall_back_on_encoders_and_say_so(so100):
    frame = corner_frame(so100, 3, noise_px=0.3, hidden_boards=("gripper", "jaw"))
    estimate = solve(so100, frame, encoders=True)
    assert estimate.status == DEGRADED
    assert set(estimate.unobserved_joints) >= {"gripper"}
    assert any("encoder + offset prior" in r for r in estimate.reasons)
    error = estimate.joints["gripper"] - frame.scene.angles[5]
    assert abs(error) < 3 * estimate.joint_sigmas["gripper"]
    assert estimate.joint_sigmas["gripper"] > 0.1  # the offset prior's width, not a vision sigma


@pytest.mark.parametrize("hidden", [("lower_arm",), ("shoulder", "upper_arm", "lower_arm"),
                                    ("shoulder", "upper_arm", "lower_arm", "wrist")])
@pytest.mark.parametrize("encoders", [False, True])
def test_occluded_boards(so100, hidden, encoders):
    """With link boards hidden, every joint a seen board still pins down comes out right."""
    for seed in range(6):
        frame = corner_frame(so100, seed, noise_px=0.3, hidden_boards=hidden)
        estimate = solve(so100, frame, encoders)
        assert estimate.status != FAILED, estimate.reasons
        errors = angle_errors(estimate, frame.scene, so100.model.joint_names)
        for j, name in enumerate(so100.model.joint_names):
            if name not in estimate.unobserved_joints:
                assert abs(errors[j]) < max(5 * estimate.joint_sigmas[name], 1e-3), (seed, name)


def test_upside_down_arm(so100):
    for seed in range(5):
        frame = corner_frame(so100, seed, noise_px=0.3, upside_down=True)
        estimate = solve(so100, frame)
        errors = angle_errors(estimate, frame.scene, so100.model.joint_names)
        observed = [j for j, n in enumerate(so100.model.joint_names) if n not in estimate.unobserved_joints]
        assert np.all(np.abs(errors[observed]) < np.radians(1)), (seed, np.degrees(errors))
        assert camera_error_m(estimate, frame.scene) < 0.01


def test_unknown_marker_ids_are_ignored(so100):
    from fidex_graph.vision.board_observation import group_by_board
    from fidex_graph.vision.detection import MarkerDetection
    from fidex_graph.synthetic.scenes import project_corners
    frame = frame_where(so100, sees_every_link, noise_px=0.3)
    corners = project_corners(so100, frame.scene)
    strays = [MarkerDetection(i, np.array([[10, 10], [30, 10], [30, 30], [10, 30]]) + 40.0 * i) for i in (3, 40, 249)]
    detections = [MarkerDetection(i, c) for i, c in corners.items()] + strays
    observations = group_by_board(so100.spec, detections, frame.scene.camera)
    assert sum(len(o.marker_ids) for o in observations) == len(corners)


def test_a_wrong_marker_detection_is_rejected(so100):
    frame = frame_where(so100, sees_every_link, noise_px=0.3)
    clean = solve(so100, frame)
    # Corrupt one wrist marker as if its id were decoded on the wrong square, 25 px away.
    observations = []
    for o in frame.observations:
        if o.board.name == "wrist":
            pixels = o.pixels.copy()
            pixels[0] += 25.0
            o = BoardObservation(o.board, o.marker_ids, o.board_p, pixels)
        observations.append(o)
    corrupted = estimate_frame(so100.model, observations, frame.scene.camera, SIZE, None, EstimatorConfig())
    assert corrupted.rejected_markers == [observations[[o.board.name for o in observations].index("wrist")].marker_ids[0]]
    for name in so100.model.joint_names:
        assert abs(corrupted.joints[name] - clean.joints[name]) < 2 * clean.joint_sigmas[name]


def test_statuses_say_why(so100):
    frame = frame_where(so100, sees_every_link, noise_px=0.3)
    assert estimate_frame(so100.model, [], frame.scene.camera, SIZE).status == FAILED
    single_markers = [o.without(set(o.marker_ids[1:])) for o in frame.observations]
    lonely = estimate_frame(so100.model, single_markers, frame.scene.camera, SIZE)
    assert lonely.status == FAILED and "2 or more markers" in lonely.reasons[0]
    only_wrist = [o for o in frame.observations if o.board.name == "wrist"]
    lone = estimate_frame(so100.model, only_wrist, frame.scene.camera, SIZE)
    assert lone.status == FAILED and "only one link" in lone.reasons[0]
    no_base = [o for o in frame.observations if o.board.name != "base"]
    gauge = estimate_frame(so100.model, no_base, frame.scene.camera, SIZE)
    assert gauge.status == DEGRADED and any("gauge unobservable" in r for r in gauge.reasons)
    assert "shoulder_pan" in gauge.unobserved_joints
    # The gauge does not touch the joints after shoulder_pan.
    errors = angle_errors(gauge, frame.scene, so100.model.joint_names)
    assert np.all(np.abs(errors[1:]) < np.radians(1))


def test_uncalibrated_camera_estimates_the_focal_length(so100):
    for seed in range(4):
        frame = corner_frame(so100, seed, noise_px=0.3)
        estimate = solve(so100, frame, camera=None)
        assert estimate.status == DEGRADED and any("focal length estimated" in r for r in estimate.reasons)
        focal = estimate.camera_matrix[0, 0]
        assert abs(focal - 900.0) < max(4 * estimate.focal_sigma_px, 2.0), (seed, focal, estimate.focal_sigma_px)


def test_joint_at_its_limit_is_reported(so100):
    frame = frame_where(so100, sees_every_link)
    model = so100.model
    j = model.joint_index("gripper")
    # Pretend the true jaw angle is the model's lower limit by tightening the limit to it.
    from dataclasses import replace
    from fidex_graph.model.robot_model import RobotModel
    joints = list(model.joints)
    joints[j] = replace(joints[j], lower=float(frame.scene.angles[j]))
    tight = RobotModel(model.name, model.root, tuple(joints))
    estimate = estimate_frame(tight, frame.observations, frame.scene.camera, SIZE)
    assert estimate.status == DEGRADED and any("at a limit" in r for r in estimate.reasons)


def test_encoder_readings_must_cover_every_joint(so100):
    frame = frame_where(so100, sees_every_link)
    with pytest.raises(ValueError, match="missing"):
        estimate_frame(so100.model, frame.observations, frame.scene.camera, SIZE, {"gripper": 0.1})

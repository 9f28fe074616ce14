"""Every custom factor's Jacobians against a central-difference derivative, at random points."""

import gtsam
import numpy as np
import pytest

from fidex_graph import keys
from fidex_graph.board_observation import BoardObservation
from fidex_graph.factors import (CornerFactorSetup, KinematicsCache, PosePriorSetup, corner_residual,
                                 corner_setup, huber_rescale, joint_limit_residual, make_corner_factor,
                                 make_joint_limit_factor, make_pose_prior_factor, pose_prior_residual)

STEP = 1e-6


def random_pose(rng, scale=1.0):
    return gtsam.Pose3.Expmap(rng.normal(size=6) * scale).matrix()


def camera_facing(base_p):
    """A base_T_camera 0.6 m from `base_p`, looking at it."""
    eye = base_p + np.array([0.4, -0.3, 0.35])
    forward = (base_p - eye) / np.linalg.norm(base_p - eye)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    out = np.eye(4)
    out[:3, :3] = np.stack([right, down, forward], axis=1)
    out[:3, 3] = eye
    return out


def numeric_jacobian(f, x0, perturb):
    columns = []
    for i in range(len(x0)):
        dx = np.zeros(len(x0))
        dx[i] = STEP
        columns.append((f(perturb(x0, dx)) - f(perturb(x0, -dx))) / (2 * STEP))
    return np.stack(columns, axis=1)


def observation_for(board, count=4):
    """The first `count` markers of a board; pixels are filled in by each test."""
    return BoardObservation(board, board.ids[:count], board.marker_corners()[:count], np.zeros((count, 4, 2)))


@pytest.mark.parametrize("focal,shift,huber", [(None, 0.0, 1e9), (880.0, 0.7, 1e9), (910.0, -0.4, 3.0)])
@pytest.mark.parametrize("board_names", [("wrist",), ("jaw", "base"), ("base", "shoulder", "gripper")])
def test_corner_jacobians(so100, board_names, focal, shift, huber):
    rng = np.random.default_rng(7)
    model = so100.model
    angles = rng.uniform(-0.8, 0.8, size=6)
    observations = [observation_for(so100.spec.board(name)) for name in board_names]
    base_T_camera = camera_facing(model.link_poses(angles)[observations[0].board.link][:3, 3])
    setup = corner_setup(model, observations, sigma_px=0.5, huber_k=huber,
                         camera_matrix=np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]),
                         estimate_focal=focal is not None, model_shift=True)
    # Measurements scattered around the image centre, so Huber is active on some markers when enabled.
    setup = CornerFactorSetup(**{**setup.__dict__, "pixels": rng.normal(size=setup.pixels.shape) * 3 + 500})

    def residual(x):
        pose = gtsam.Pose3(base_T_camera).retract(x[:6]).matrix()
        f = focal + x[12] if focal is not None else None
        return corner_residual(setup, pose, model.kinematics(angles + x[6:12]), f, shift + x[-1], False)[0]

    dim = 6 + 6 + (focal is not None) + 1
    numeric = numeric_jacobian(residual, np.zeros(dim), lambda x, dx: x + dx)
    _, split = corner_residual(setup, base_T_camera, model.kinematics(angles), focal, shift, True)
    analytic = np.concatenate(split, axis=1)
    assert analytic.shape == numeric.shape
    np.testing.assert_allclose(analytic, numeric, atol=1e-4 * max(1, np.abs(numeric).max()))
    # Joints that do not move a board's link get exactly zero columns.
    for j in range(6):
        rows_moved = np.repeat([model.depends_on(o.board.link)[j] for o in observations], [8 * 4] * len(observations))
        assert np.all(analytic[~rows_moved, 6 + j] == 0)


@pytest.mark.parametrize("board_name", ["shoulder", "gripper", "jaw"])
def test_pose_prior_jacobians(so100, board_name):
    rng = np.random.default_rng(3)
    model = so100.model
    board = so100.spec.board(board_name)
    angles = rng.uniform(-1, 1, size=6)
    base_T_camera = random_pose(rng)
    measured = random_pose(rng, 0.5)
    information = np.linalg.qr(rng.normal(size=(6, 6)))[1] * 10
    setup = PosePriorSetup(board.link, board.link_T_board, measured, information, huber_k=1e9)
    chain_joints = model.joints_to(board.link)

    def residual(x):
        pose = gtsam.Pose3(base_T_camera).retract(x[:6]).matrix()
        q = angles.copy()
        q[list(chain_joints)] += x[6:]
        return pose_prior_residual(setup, pose, model.kinematics(q), chain_joints, False)[0]

    numeric = numeric_jacobian(residual, np.zeros(6 + len(chain_joints)), lambda x, dx: x + dx)
    _, split = pose_prior_residual(setup, base_T_camera, model.kinematics(angles), chain_joints, True)
    np.testing.assert_allclose(np.concatenate(split, axis=1), numeric, atol=1e-5 * np.abs(numeric).max())


def test_huber_rescale_is_the_robust_loss_and_its_derivative():
    rng = np.random.default_rng(0)
    jacobian = rng.normal(size=(8, 3))
    base = rng.normal(size=8) * 3
    for k in (1.0, 4.5, 100.0):
        residual, rescaled_jac = huber_rescale(base, jacobian, k)
        e = np.linalg.norm(base)
        expected_loss = e * e / 2 if e <= k else k * e - k * k / 2
        assert np.isclose(residual @ residual / 2, expected_loss)
        numeric = numeric_jacobian(lambda x: huber_rescale(base + jacobian @ x, None, k)[0], np.zeros(3),
                                   lambda x, dx: x + dx)
        np.testing.assert_allclose(rescaled_jac, numeric, atol=1e-6)


def test_joint_limit_hinge():
    assert joint_limit_residual(0.5, -1, 1, 0.01) == (0.0, 0.0)
    value, slope = joint_limit_residual(1.2, -1, 1, 0.01)
    assert np.isclose(value, 20.0) and slope == 100.0
    value, slope = joint_limit_residual(-1.1, -1, 1, 0.01)
    assert np.isclose(value, -10.0) and slope == 100.0


def test_gtsam_factors_match_residual_functions(so100):
    """The CustomFactor wrappers feed GTSAM the same error and Jacobian shapes (a wrong shape segfaults)."""
    rng = np.random.default_rng(5)
    model = so100.model
    cache = KinematicsCache(model)
    angles = rng.uniform(-0.5, 0.5, size=6)
    board = so100.spec.board("gripper")
    base_T_camera = camera_facing(model.link_poses(angles)["gripper"][:3, 3])
    values = gtsam.Values()
    values.insert(keys.camera_key(), gtsam.Pose3(base_T_camera))
    for j, a in enumerate(angles):
        values.insert(keys.joint_key(j), float(a))
    values.insert(keys.shift_key(), 0.3)
    setup = corner_setup(model, [observation_for(board)], sigma_px=0.5, huber_k=4.5,
                         camera_matrix=np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]),
                         estimate_focal=False, model_shift=True)
    corner = make_corner_factor(model, cache, setup)
    prior = make_pose_prior_factor(model, cache, PosePriorSetup("gripper", board.link_T_board,
                                                                random_pose(rng, 0.3), np.eye(6), 4.1))
    limit = make_joint_limit_factor(0, -0.1, 0.1, 1e-3)
    for factor, rows in ((corner, 32), (prior, 6), (limit, 1)):
        linear = factor.linearize(values)
        a, b = linear.jacobian()
        assert a.shape[0] == rows and np.all(np.isfinite(a)) and factor.error(values) >= 0

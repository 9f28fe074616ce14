"""Every custom factor's Jacobians against a central-difference derivative, at random points."""

import gtsam
import numpy as np
import pytest

from fidex_graph.graph import keys
from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.graph.factors import (KinematicsCache, PosePriorSetup, body_corner_residual, corner_residual,
                                       corner_setup, make_body_corner_factor,
                                       huber_loss_blocks, huber_weighted_blocks, huber_whitened_norm,
                                       joint_limit_residual, make_corner_factor, make_joint_limit_factor,
                                       make_pose_prior_factor, pose_prior_residuals)
from fidex_graph.model.transforms import so3_log_many, so3_right_jacobian_inverse_many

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


def observation_for(board, count=4, rng=None):
    """The first `count` markers of a board, "detected" as 20 px squares scattered over the image."""
    rng = np.random.default_rng(11) if rng is None else rng
    square = np.array([[0, 0], [20, 0], [20, 20], [0, 20.0]])
    pixels = square[None] + rng.uniform([200, 100], [1000, 600], size=(count, 1, 2)) + rng.normal(size=(count, 4, 2))
    return BoardObservation(board, board.ids[:count], board.marker_corners()[:count], pixels)


@pytest.mark.parametrize("focal,shift", [(None, 0.0), (880.0, 0.7), (910.0, -0.4)])
@pytest.mark.parametrize("board_names", [("wrist",), ("jaw", "base"), ("base", "shoulder", "gripper")])
def test_corner_jacobians(so100, board_names, focal, shift):
    rng = np.random.default_rng(7)
    model = so100.model
    angles = rng.uniform(-0.8, 0.8, size=6)
    observations = [observation_for(so100.spec.board(name)) for name in board_names]
    base_T_camera = camera_facing(model.link_poses(angles)[observations[0].board.link][:3, 3])
    setup = corner_setup(model, observations, sigma_px=0.5, huber_k=4.5,
                         camera_matrix=np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]),
                         estimate_focal=focal is not None, model_shift=True)

    def residual(x):
        pose = gtsam.Pose3(base_T_camera).retract(x[:6]).matrix()
        f = focal + x[12] if focal is not None else None
        return corner_residual(setup, pose, model.kinematics(angles + x[6:12]), f, shift + x[-1], False)[0].ravel()

    dim = 6 + 6 + (focal is not None) + 1
    numeric = numeric_jacobian(residual, np.zeros(dim), lambda x, dx: x + dx)
    blocks, block_jacobians = corner_residual(setup, base_T_camera, model.kinematics(angles), focal, shift, True)
    analytic = block_jacobians.reshape(blocks.size, -1)
    assert analytic.shape == numeric.shape
    np.testing.assert_allclose(analytic, numeric, atol=1e-4 * max(1, np.abs(numeric).max()))
    # Joints that do not move a board's link get exactly zero columns.
    for j in range(6):
        rows_moved = np.repeat([model.depends_on(o.board.link)[j] for o in observations], [8 * 4] * len(observations))
        assert np.all(analytic[~rows_moved, 6 + j] == 0)


@pytest.mark.parametrize("focal,shift", [(None, None), (None, 0.6), (880.0, -0.3)])
def test_body_corner_jacobians(focal, shift):
    # The cube's five boards on one free body, at a random pose in front of a random camera.
    from fidex_graph.model.objects import load_object

    rng = np.random.default_rng(5)
    observations = [observation_for(board, rng=rng) for board in load_object("cube").boards]
    base_T_body = random_pose(rng, 0.3)
    base_T_camera = camera_facing(base_T_body[:3, 3])
    setup = corner_setup(None, observations, sigma_px=0.5, huber_k=4.5,
                         camera_matrix=np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]]),
                         estimate_focal=focal is not None, model_shift=shift is not None)
    extra = [v for v in (focal, shift) if v is not None]

    def residual(x):
        camera = gtsam.Pose3(base_T_camera).retract(x[:6]).matrix()
        body = gtsam.Pose3(base_T_body).retract(x[6:12]).matrix()
        moved = np.array(extra) + x[12:]
        return body_corner_residual(setup, camera, body, moved[0] if focal is not None else None,
                                    moved[-1] if shift is not None else 0.0, False)[0].ravel()

    numeric = numeric_jacobian(residual, np.zeros(12 + len(extra)), lambda x, dx: x + dx)
    blocks, block_jacobians = body_corner_residual(setup, base_T_camera, base_T_body, focal, shift or 0.0, True)
    np.testing.assert_allclose(block_jacobians.reshape(blocks.size, -1), numeric,
                               atol=1e-4 * max(1, np.abs(numeric).max()))

    # The gtsam factor gives the IRLS-weighted blocks of the same Jacobian, keys in order.
    camera_key, body_key = keys.camera_key(), keys.object_key(0)
    focal_key, shift_key = (keys.focal_key() if focal is not None else None), (
        keys.shift_key() if shift is not None else None)
    factor = make_body_corner_factor(setup, camera_key, body_key, focal_key, shift_key)
    values = gtsam.Values()
    values.insert(camera_key, gtsam.Pose3(base_T_camera))
    values.insert(body_key, gtsam.Pose3(base_T_body))
    for key, value in ((focal_key, focal), (shift_key, shift)):
        if key is not None:
            values.insert(key, value)
    whitened = huber_weighted_blocks(blocks, block_jacobians, 4.5)[1].reshape(blocks.size, -1)
    linear = factor.linearize(values)
    np.testing.assert_allclose(np.hstack([linear.jacobian()[0]]), whitened, atol=1e-9)


@pytest.mark.parametrize("board_names", [("shoulder",), ("gripper", "jaw"), ("base", "upper_arm", "wrist")])
def test_pose_prior_jacobians(so100, board_names):
    rng = np.random.default_rng(3)
    model = so100.model
    angles = rng.uniform(-1, 1, size=6)
    base_T_camera = random_pose(rng)
    setups = [PosePriorSetup(so100.spec.board(name).link, so100.spec.board(name).link_T_board, random_pose(rng, 0.5),
                             np.linalg.qr(rng.normal(size=(6, 6)))[1] * 10, huber_k=1e9) for name in board_names]
    depends = np.array([model.depends_on(s.link) for s in setups])

    def residual(x):
        pose = gtsam.Pose3(base_T_camera).retract(x[:6]).matrix()
        return pose_prior_residuals(setups, pose, model.kinematics(angles + x[6:]), depends, False)[0].ravel()

    numeric = numeric_jacobian(residual, np.zeros(12), lambda x, dx: x + dx)
    blocks, jacobian = pose_prior_residuals(setups, base_T_camera, model.kinematics(angles), depends, True)
    np.testing.assert_allclose(jacobian.reshape(blocks.size, -1), numeric, atol=1e-5 * np.abs(numeric).max())
    for b in range(len(setups)):
        assert np.all(jacobian[b][:, 6:][:, ~depends[b]] == 0)  # joints past a board's link do not move it


def test_rotation_log_and_its_derivative_near_zero_and_half_turns():
    rng = np.random.default_rng(4)
    vectors = np.concatenate([rng.normal(size=(20, 3)) * 1.2, [[1e-9, 0, 0], [0, np.pi - 1e-5, 0]]])
    rotations = np.array([gtsam.Rot3.Expmap(v).matrix() for v in vectors])
    logs = so3_log_many(rotations)
    for log, rotation in zip(logs, rotations):
        np.testing.assert_allclose(gtsam.Rot3.Expmap(log).matrix(), rotation, atol=1e-9)
    inverse = so3_right_jacobian_inverse_many(logs[:20])
    for log, rotation, jr_inv in zip(logs[:20], rotations[:20], inverse):
        numeric = numeric_jacobian(lambda d: gtsam.Rot3.Logmap(gtsam.Rot3(rotation @ gtsam.Rot3.Expmap(d).matrix())),
                                   np.zeros(3), lambda x, dx: x + dx)
        np.testing.assert_allclose(jr_inv, numeric, atol=1e-6)


def test_huber_blocks_give_the_robust_cost_and_irls_weights():
    rng = np.random.default_rng(0)
    k = 4.5
    blocks = rng.normal(size=(5, 8)) * np.array([[0.5], [1.0], [3.0], [10.0], [100.0]])
    jacobians = rng.normal(size=(5, 8, 3))
    norms = np.linalg.norm(blocks, axis=1)
    huber = np.where(norms <= k, norms**2 / 2, k * norms - k * k / 2)
    loss = huber_loss_blocks(blocks, k)
    np.testing.assert_allclose(np.sum(loss**2, axis=1) / 2, huber)
    np.testing.assert_allclose([huber_whitened_norm(float(np.linalg.norm(b)), k) for b in loss], norms)
    weighted, weighted_jac = huber_weighted_blocks(blocks, jacobians, k)
    weights = np.minimum(1, k / norms)
    np.testing.assert_allclose(weighted, blocks * np.sqrt(weights)[:, None])
    np.testing.assert_allclose(weighted_jac, jacobians * np.sqrt(weights)[:, None, None])
    # The IRLS gradient is the gradient of the Huber cost: sum_i psi(e_i)/e_i J_i^T r_i.
    gradient = np.einsum("nmd,nm->d", weighted_jac, weighted)
    psi_over_e = np.where(norms <= k, 1.0, k / norms)
    np.testing.assert_allclose(gradient, np.einsum("n,nmd,nm->d", psi_over_e, jacobians, blocks))


def test_joint_limit_hinge():
    value, slope = joint_limit_residual(np.array([0.5, 1.2, -1.1]), np.full(3, -1.0), np.ones(3), 0.01)
    np.testing.assert_allclose(value, [0.0, 20.0, -10.0])
    np.testing.assert_allclose(slope, [0.0, 100.0, 100.0])


def test_joint_limit_factor_jacobian_matches_central_differences():
    joint_keys = tuple(keys.joint_key(j) for j in range(4))
    factor = make_joint_limit_factor(np.full(4, -1.0), np.ones(4), 0.01, joint_keys)
    point = np.array([0.5, 1.2, -1.1, -0.3])  # inside, above, below, inside: away from the hinges' kinks

    def at(angles):
        values = gtsam.Values()
        for key, angle in zip(joint_keys, angles):
            values.insert(key, float(angle))
        return values

    numeric = np.zeros((4, 4))
    for i in range(4):
        step = np.zeros(4)
        step[i] = 1e-7
        numeric[:, i] = (factor.unwhitenedError(at(point + step)) - factor.unwhitenedError(at(point - step))) / 2e-7
    jacobian, _ = factor.linearize(at(point)).jacobian()
    np.testing.assert_allclose(jacobian, numeric, atol=1e-5)
    np.testing.assert_allclose(np.diag(jacobian), [0, 100, 100, 0])


def test_gtsam_factors_match_residual_functions(so100):
    """The CustomFactor wrappers feed GTSAM the same error and Jacobian shapes (a wrong shape segfaults)."""
    rng = np.random.default_rng(5)
    model = so100.model
    joint_keys = tuple(keys.joint_key(j) for j in range(6))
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
    corner = make_corner_factor(cache, setup, keys.camera_key(), joint_keys, shift=keys.shift_key())
    prior = make_pose_prior_factor(cache, [PosePriorSetup("gripper", board.link_T_board, random_pose(rng, 0.3),
                                                          np.eye(6), 4.1)], keys.camera_key(), joint_keys)
    limit = make_joint_limit_factor(np.full(6, -0.1), np.full(6, 0.1), 1e-3, joint_keys)
    for factor, rows in ((corner, 32), (prior, 6), (limit, 6)):
        linear = factor.linearize(values)
        a, b = linear.jacobian()
        assert a.shape[0] == rows and np.all(np.isfinite(a)) and factor.error(values) >= 0
    # The corner factor's cost is the sum of per-marker Huber costs of the plain residual blocks.
    blocks, _ = corner_residual(setup, base_T_camera, model.kinematics(angles), None, 0.3, False)
    norms = np.linalg.norm(blocks, axis=1)
    expected = np.sum(np.where(norms <= 4.5, norms**2 / 2, 4.5 * norms - 4.5**2 / 2))
    assert np.isclose(corner.error(values), expected)

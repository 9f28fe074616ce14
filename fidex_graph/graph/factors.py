"""The per-frame graph's custom factors, each error function beside its Jacobians.

All residuals are whitened inside the factor (unit noise models) so that the robust
weighting can act per marker on blocks of a stacked residual, the way gtsam's Robust noise
model acts on a whole factor. Every corner of the image goes into one factor: a Python
callback costs far more than the numpy work inside it, so one vectorised call per
linearisation beats one call per board or per marker, while each marker still keeps its
own robust loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.projection import normalized, project, project_with_jacobian
from fidex_graph.model.robot_model import Kinematics, RobotModel
from fidex_graph.model.transforms import (invert, skew_many, so3_log_many, so3_right_jacobian_inverse_many,
                                          transform_points)


class KinematicsCache:
    """Forward kinematics of one frame's joint values, for that frame's marker factor.

    LM evaluates the error at an accepted step and then linearises at the same Values, and the
    covariance and outlier checks revisit the solution: FK runs once per distinct angle vector.
    """

    def __init__(self, model: RobotModel):
        self.model = model
        self._angles: bytes | None = None
        self._kinematics: Kinematics | None = None

    def at(self, angles: np.ndarray) -> Kinematics:
        """Forward kinematics at `angles` (rad, model order)."""
        signature = np.ascontiguousarray(angles, float).tobytes()
        if signature != self._angles:
            self._kinematics = self.model.kinematics(np.asarray(angles, float))
            self._angles = signature
        return self._kinematics


def huber_loss_blocks(blocks: np.ndarray, k: float) -> np.ndarray:
    """Blocks (n, m) rescaled so each one's squared norm is 2 * Huber(||block||): the robust cost."""
    norms = np.linalg.norm(blocks, axis=1, keepdims=True)
    scale = np.where(norms > k, np.sqrt(np.maximum(2 * k * norms - k * k, 0.0)) / np.maximum(norms, 1e-300), 1.0)
    return blocks * scale


def huber_weighted_blocks(blocks: np.ndarray, jacobians: np.ndarray, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Blocks (n, m) and Jacobians (n, m, d) scaled by sqrt(w), w = min(1, k / ||block||).

    Iteratively reweighted least squares, as gtsam's Robust noise model linearises: its fixed
    point is the Huber minimum and its steps are full Gauss-Newton steps of the weighted problem.
    """
    norms = np.linalg.norm(blocks, axis=1)
    root_weight = np.sqrt(np.minimum(1.0, k / np.maximum(norms, 1e-300)))
    return blocks * root_weight[:, None], jacobians * root_weight[:, None, None]


def insert_double(values: gtsam.Values, key: int, value: float) -> None:
    """values.insert of a double, by keyword: pybind11 then skips the 45 overloads before the
    double's at once instead of trying to convert the number to each (4x faster, measured)."""
    values.insert(key, c=float(value))


def huber_whitened_norm(rescaled_norm, k: float):
    """The whitened norm e of blocks that huber_loss_blocks turned into norm sqrt(2 k e - k^2)."""
    rescaled_norm = np.asarray(rescaled_norm, float)
    return np.where(rescaled_norm <= k, rescaled_norm, (rescaled_norm**2 + k * k) / (2 * k))


def _robust_callback(read, residual_function, widths: list[int], k: float):
    """A CustomFactor error function with per-block Huber weighting, as gtsam's Robust model does it.

    Evaluating the error returns blocks whose squared norm is the Huber cost; linearising returns
    the IRLS-weighted blocks and Jacobians. `read(values)` gives the factor's inputs as a tuple of
    arrays; `residual_function(inputs, want_jacobians)` gives whitened blocks (n, m) and, when
    asked, Jacobians (n, m, d) whose columns are the factor's keys in order, `widths` columns each
    (a key's tangent dimension).

    The last linearisation is kept: iSAM2 relinearises every factor of the window in a batch step,
    but at the same linearisation point for all variables it did not move, so most of those calls
    repeat the previous one exactly.
    """
    last: dict[str, tuple] = {}

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        inputs = read(values)
        signature = b"".join(np.ascontiguousarray(x, float).tobytes() for x in inputs)
        if jacobians is None:
            return huber_loss_blocks(residual_function(inputs, False)[0], k).ravel()
        if last.get("signature") != signature:
            blocks, block_jacobians = residual_function(inputs, True)
            blocks, block_jacobians = huber_weighted_blocks(blocks, block_jacobians, k)
            stacked = block_jacobians.reshape(blocks.size, -1)
            bounds = np.cumsum([0, *widths])
            last["signature"] = signature
            last["result"] = (blocks.ravel(), [stacked[:, a:b] for a, b in zip(bounds[:-1], bounds[1:])])
        residual, columns = last["result"]
        for i, column in enumerate(columns):
            jacobians[i] = column
        return residual

    return error


@dataclass(frozen=True)
class CornerFactorSetup:
    """What the image's corner factor needs besides the variables."""

    links: tuple[str, ...]  # the distinct links carrying markers
    corner_link: np.ndarray  # (4n,) index into `links` of each corner's link
    link_p: np.ndarray  # (4n, 3) each marker's corners in its link frame (m)
    depends: np.ndarray  # (4n, n_joints) bool: which joints move each corner
    pixels: np.ndarray  # (n, 4, 2) measured undistorted corners (px)
    inward: np.ndarray  # (n, 4, 2) unit image direction from each measured corner to its marker's centre
    sigma_px: np.ndarray  # (n,) each marker's corner sigma (px)
    huber_k: float
    camera_matrix: np.ndarray  # K; its focal length is replaced by the variable when estimated
    estimate_focal: bool
    model_shift: bool


def corner_setup(model: RobotModel | None, observations: list[BoardObservation], sigma_px: float,
                 recovered_sigma_scale: float = 1.0, **kwargs) -> CornerFactorSetup:
    """The image's corners as one factor's data; recovered markers get `recovered_sigma_scale` x sigma.
    `model` None: the boards ride one free body (an object), which no joint moves."""
    links, link_p, depends, pixels = [], [], [], []
    recovered = np.concatenate([o.recovered for o in observations])
    sigmas = np.where(recovered, sigma_px * recovered_sigma_scale, sigma_px)
    for observation in observations:
        board = observation.board
        link_p.append(transform_points(board.link_T_board, observation.board_p.reshape(-1, 3)).reshape(-1, 4, 3))
        links += [board.link] * len(observation.marker_ids)
        moved_by = model.depends_on(board.link) if model is not None else np.zeros(0, bool)
        depends.append(np.tile(moved_by, (4 * len(observation.marker_ids), 1)))
        pixels.append(observation.pixels)
    distinct = tuple(dict.fromkeys(links))
    corner_link = np.repeat([distinct.index(link) for link in links], 4)
    pixels = np.concatenate(pixels)
    # The detector's shift acts along the measured diagonals; their direction is known to a few
    # percent of a marker's size, and the shift is ~1 px, so taking it as data costs ~0.03 px.
    towards = pixels.mean(axis=1, keepdims=True) - pixels
    inward = towards / np.linalg.norm(towards, axis=2, keepdims=True)
    return CornerFactorSetup(distinct, corner_link, np.concatenate(link_p).reshape(-1, 3), np.concatenate(depends),
                             pixels, inward, sigmas, **kwargs)


def corner_residual(setup: CornerFactorSetup, base_T_camera: np.ndarray, kinematics: Kinematics,
                    focal: float | None, shift: float, want_jacobians: bool):
    """Whitened corner residuals, one block per marker (n, 8), and their Jacobians (n, 8, d).

    The predicted corner is the projected one moved `shift` px towards its marker's centre.
    Jacobian columns: camera pose tangent (6), one per joint, then focal and shift when present
    (FrameKeys.marker_keys' order).
    """
    projection = _CornerProjection(setup, base_T_camera, kinematics.base_T_link, focal, shift, want_jacobians)
    if not want_jacobians:
        return projection.residual, None
    # A joint turns a point about its axis, which in the camera frame is the rotated axis through
    # the rotated joint centre.
    camera_T_base = projection.camera_T_base
    camera_axes = kinematics.base_axes @ camera_T_base[:3, :3].T
    camera_origins = transform_points(camera_T_base, kinematics.base_origins)
    d_joints = _turn_rates(camera_axes, camera_origins, projection.camera_p) * setup.depends[:, None, :]
    return projection.residual, projection.jacobian(d_joints)


def body_corner_residual(setup: CornerFactorSetup, base_T_camera: np.ndarray, base_T_body: np.ndarray,
                         focal: float | None, shift: float, want_jacobians: bool):
    """corner_residual for markers on one free rigid body (an object: `setup.links` is its one
    body) whose pose `base_T_body` (4x4, m) is a variable. Jacobian columns: camera pose tangent
    (6), body pose tangent (6, gtsam order: rotation then translation, right perturbation), then
    focal and shift when present."""
    projection = _CornerProjection(setup, base_T_camera, {setup.links[0]: base_T_body}, focal, shift, want_jacobians)
    if not want_jacobians:
        return projection.residual, None
    # base_T_body Exp(xi) moves body point p by R (omega x p + v) in the base, R the body's rotation:
    # in the camera frame, camera_R_body (-[p]x omega + v).
    camera_R_body = projection.camera_T_base[:3, :3] @ base_T_body[:3, :3]
    identity = np.broadcast_to(np.eye(3), (len(setup.link_p), 3, 3))
    d_body = camera_R_body @ np.concatenate([-skew_many(setup.link_p), identity], axis=2)
    return projection.residual, projection.jacobian(d_body)


class _CornerProjection:
    """The setup's corners projected at one camera pose and one pose per link: the whitened
    residual, and the pieces every Jacobian of it shares."""

    def __init__(self, setup: CornerFactorSetup, base_T_camera: np.ndarray, base_T_link: dict[str, np.ndarray],
                 focal: float | None, shift: float, want_jacobians: bool):
        self.setup, self.focal = setup, focal
        camera_matrix = setup.camera_matrix.copy()
        if focal is not None:
            camera_matrix[0, 0] = camera_matrix[1, 1] = focal
        n = len(setup.pixels)
        # Straight to the camera frame: camera_T_link for each distinct link, gathered per corner.
        self.camera_T_base = invert(base_T_camera)
        camera_T_links = np.array([self.camera_T_base @ base_T_link[link] for link in setup.links])
        per_corner = camera_T_links[setup.corner_link]
        self.camera_p = np.einsum("nij,nj->ni", per_corner[:, :3, :3], setup.link_p) + per_corner[:, :3, 3]
        if want_jacobians:
            pixel, self.d_pixel = project_with_jacobian(camera_matrix, self.camera_p)
        else:
            pixel = project(camera_matrix, self.camera_p)
        predicted = pixel.reshape(n, 4, 2) + shift * setup.inward
        self.residual = ((predicted - setup.pixels) / setup.sigma_px[:, None, None]).reshape(n, 8)

    def jacobian(self, d_point_variables: np.ndarray) -> np.ndarray:
        """(n, 8, d): the camera pose's columns, those of d camera_p / d (the other variables)
        (N, 3, k) through the pinhole, then focal and shift when the setup has them."""
        setup, camera_p = self.setup, self.camera_p
        d_point = np.concatenate([skew_many(camera_p), -np.broadcast_to(np.eye(3), (len(camera_p), 3, 3)),
                                  d_point_variables], axis=2)
        # Through the pinhole, written out: batched 2x3 products are slow in numpy.
        columns = [_project_derivative(self.d_pixel, d_point)]
        if self.focal is not None:
            columns.append(normalized(camera_p)[:, :, None])
        if setup.model_shift:
            columns.append(setup.inward.reshape(-1, 2, 1))
        d_predicted = np.concatenate(columns, axis=2) if len(columns) > 1 else columns[0]
        return d_predicted.reshape(len(setup.pixels), 8, -1) / setup.sigma_px[:, None, None]


def _turn_rates(axes: np.ndarray, origins: np.ndarray, points: np.ndarray) -> np.ndarray:
    """axis_j x (point_n - origin_j) for every point and joint: (N, 3, n), written out for speed."""
    w, o, p = axes.T[None], origins.T[None], points[:, :, None]
    offset = p - o
    return np.concatenate([w[:, 1:2] * offset[:, 2:3] - w[:, 2:3] * offset[:, 1:2],
                           w[:, 2:3] * offset[:, 0:1] - w[:, 0:1] * offset[:, 2:3],
                           w[:, 0:1] * offset[:, 1:2] - w[:, 1:2] * offset[:, 0:1]], axis=1)


def _project_derivative(d_pixel: np.ndarray, d_point: np.ndarray) -> np.ndarray:
    """d_pixel (N, 2, 3) @ d_point (N, 3, D) using the pinhole Jacobian's zeros (row 0 has no y, row 1 no x)."""
    row_u = d_pixel[:, 0, 0:1] * d_point[:, 0] + d_pixel[:, 0, 2:3] * d_point[:, 2]
    row_v = d_pixel[:, 1, 1:2] * d_point[:, 1] + d_pixel[:, 1, 2:3] * d_point[:, 2]
    return np.stack([row_u, row_v], axis=1)


def make_corner_factor(cache: KinematicsCache, setup: CornerFactorSetup, camera: int, joints: tuple[int, ...],
                       focal: int | None = None, shift: int | None = None) -> gtsam.CustomFactor:
    """The image's corner factor on the camera pose, its joint angles and, when the setup asks for
    them, the focal length and the corner shift (keys as given)."""
    if setup.estimate_focal != (focal is not None) or setup.model_shift != (shift is not None):
        raise ValueError("the corner setup and the focal/shift keys disagree")
    factor_keys = [camera, *joints] + ([focal] if focal is not None else []) + ([shift] if shift is not None else [])
    widths = [6] + [1] * (len(factor_keys) - 1)

    def read(values: gtsam.Values):
        return (values.atPose3(camera).matrix(), np.array([values.atDouble(key) for key in joints]),
                np.array([values.atDouble(key) for key in factor_keys[1 + len(joints):]]))

    def residual(inputs, want_jacobians: bool):
        base_T_camera, angles, extra = inputs
        focal_value = extra[0] if focal is not None else None
        shift_value = extra[-1] if shift is not None else 0.0
        return corner_residual(setup, base_T_camera, cache.at(angles), focal_value, shift_value, want_jacobians)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(8 * len(setup.pixels)), factor_keys,
                              _robust_callback(read, residual, widths, setup.huber_k))


def make_body_corner_factor(setup: CornerFactorSetup, camera: int, body: int, focal: int | None = None,
                            shift: int | None = None) -> gtsam.CustomFactor:
    """The corner factor of markers on one free rigid body (an object) on the camera pose, the
    body's pose and, when the setup asks for them, the focal length and the corner shift."""
    if setup.estimate_focal != (focal is not None) or setup.model_shift != (shift is not None) or len(setup.links) != 1:
        raise ValueError("a body's corner setup has one body, and focal/shift keys as it models them")
    extra_keys = [k for k in (focal, shift) if k is not None]

    def read(values: gtsam.Values):
        return (values.atPose3(camera).matrix(), values.atPose3(body).matrix(),
                np.array([values.atDouble(key) for key in extra_keys]))

    def residual(inputs, want_jacobians: bool):
        base_T_camera, base_T_body, extra = inputs
        focal_value = extra[0] if focal is not None else None
        shift_value = extra[-1] if shift is not None else 0.0
        return body_corner_residual(setup, base_T_camera, base_T_body, focal_value, shift_value, want_jacobians)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(8 * len(setup.pixels)), [camera, body, *extra_keys],
                              _robust_callback(read, residual, [6, 6] + [1] * len(extra_keys), setup.huber_k))


@dataclass(frozen=True)
class PosePriorSetup:
    """A board's PnP pose as a measurement of the chain: camera_T_board with its covariance."""

    link: str
    link_T_board: np.ndarray
    measured_camera_T_board: np.ndarray
    sqrt_information: np.ndarray  # 6x6 upper factor: whitened = sqrt_information @ error
    huber_k: float


def pose_prior_residuals(setups: list[PosePriorSetup], base_T_camera: np.ndarray, kinematics: Kinematics,
                         depends: np.ndarray, want_jacobians: bool):
    """Whitened pose errors, one block per board (B, 6), and their Jacobians (B, 6, 6 + n_joints).

    The error of predicted P against measured M is (Log(R_M^T R_P), R_M^T (t_P - t_M)): the
    right-perturbation coordinates in which the PnP covariance was computed. `depends`
    (B, n_joints) marks the joints that move each board; the others get zero columns.
    """
    camera_T_base = invert(base_T_camera)
    predicted = np.array([camera_T_base @ kinematics.base_T_link[s.link] @ s.link_T_board for s in setups])
    measured = np.array([s.measured_camera_T_board for s in setups])
    information = np.array([s.sqrt_information for s in setups])
    rotation_p, rotation_m_t = predicted[:, :3, :3], measured[:, :3, :3].transpose(0, 2, 1)
    rotation_error = so3_log_many(rotation_m_t @ rotation_p)
    position_p = predicted[:, :3, 3]
    position_error = np.einsum("bij,bj->bi", rotation_m_t, position_p - measured[:, :3, 3])
    residual = np.einsum("bij,bj->bi", information, np.concatenate([rotation_error, position_error], axis=1))
    if not want_jacobians:
        return residual, None
    log_derivative = so3_right_jacobian_inverse_many(rotation_error) @ rotation_p.transpose(0, 2, 1)
    # The camera on the right: every predicted board moves by Exp(-delta) in the camera frame.
    d_rotation = [-log_derivative, np.zeros((len(setups), 3, 3))]
    d_position = [rotation_m_t @ skew_many(position_p), -rotation_m_t]
    # A joint turns each board about its axis, a line of the camera frame.
    axes = kinematics.base_axes @ camera_T_base[:3, :3].T  # (n, 3)
    origins = transform_points(camera_T_base, kinematics.base_origins)
    d_rotation.append((log_derivative @ axes.T) * depends[:, None, :])
    swing = np.cross(axes[None], position_p[:, None, :] - origins[None])  # (B, n, 3)
    d_position.append((rotation_m_t @ swing.transpose(0, 2, 1)) * depends[:, None, :])
    jacobian = np.concatenate([np.concatenate(d_rotation, axis=2), np.concatenate(d_position, axis=2)], axis=1)
    return residual, information @ jacobian


def make_pose_prior_factor(cache: KinematicsCache, setups: list[PosePriorSetup], camera: int,
                           joints: tuple[int, ...]) -> gtsam.CustomFactor:
    """Every board's pose prior in one factor, each board robust on its own (one block per board)."""
    factor_keys = [camera, *joints]
    depends = np.array([cache.model.depends_on(setup.link) for setup in setups])

    def read(values: gtsam.Values):
        return values.atPose3(camera).matrix(), np.array([values.atDouble(key) for key in joints])

    def residual(inputs, want_jacobians: bool):
        base_T_camera, angles = inputs
        return pose_prior_residuals(setups, base_T_camera, cache.at(angles), depends, want_jacobians)

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(6 * len(setups)), factor_keys,
                              _robust_callback(read, residual, [6] + [1] * len(joints), setups[0].huber_k))


def joint_limit_residual(angles: np.ndarray, lower: np.ndarray, upper: np.ndarray, sigma: float):
    """Hinge of each angle outside [lower, upper], over sigma (n,), and its diagonal slope (n,)."""
    below, above = angles < lower, angles > upper
    value = np.where(below, angles - lower, np.where(above, angles - upper, 0.0)) / sigma
    return value, (below | above) / sigma


def make_joint_limit_factor(lower: np.ndarray, upper: np.ndarray, sigma: float,
                            joint_keys: tuple[int, ...]) -> gtsam.CustomFactor:
    """Soft limits on every joint of one frame in one factor: one Python callback instead of one per joint."""
    joint_keys = list(joint_keys)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        value, slope = joint_limit_residual(np.array([values.atDouble(k) for k in joint_keys]), lower, upper, sigma)
        if jacobians is not None:
            set_diagonal_jacobians(jacobians, slope[:, None])
        return value

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(joint_keys)), joint_keys, error)


def set_diagonal_jacobians(jacobians, slopes: np.ndarray) -> None:
    """A CustomFactor's Jacobians when residual j depends, of each of g groups of n scalar keys
    (keys in group order), on the group's key j alone: `slopes` (n, g), d residual j / d key j of
    each group. Key g * n + j gets the column (n, 1) that is zero but for row j."""
    n, groups = slopes.shape
    columns = np.zeros((groups, n, n))
    rows = np.arange(n)
    columns[:, rows, rows] = slopes.T
    for i, column in enumerate(columns.reshape(groups * n, n, 1)):
        jacobians[i] = column

"""The per-frame graph's custom factors, each error function beside its Jacobians.

All residuals are whitened inside the factor (unit noise models) so that the per-marker
robust weighting can act on blocks of a stacked residual. Every corner of the image goes
into one factor: a Python callback costs far more than the numpy work inside it, so one
vectorised call per linearisation beats one call per board or per marker, while each
marker still keeps its own robust loss.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fidex_graph import keys
from fidex_graph.board_observation import BoardObservation
from fidex_graph.projection import normalized, project_with_jacobian
from fidex_graph.robot_model import Kinematics, RobotModel
from fidex_graph.transforms import invert, skew_many, transform_points


class KinematicsCache:
    """Forward kinematics of the current joint values, shared by every factor of one graph.

    LM evaluates all factors at the same Values, so FK runs once per distinct angle vector.
    """

    def __init__(self, model: RobotModel):
        self.model = model
        self._keys = [keys.joint_key(j) for j in range(len(model.joints))]
        self._angles: tuple[float, ...] | None = None
        self._kinematics: Kinematics | None = None

    def at(self, values: gtsam.Values) -> Kinematics:
        angles = tuple(values.atDouble(k) for k in self._keys)
        if angles != self._angles:
            self._kinematics = self.model.kinematics(np.array(angles))
            self._angles = angles
        return self._kinematics


def huber_rescale(residual: np.ndarray, jacobian: np.ndarray | None, k: float):
    """Rescale one whitened block so that its squared norm is 2 * Huber(||residual||).

    Minimising the rescaled least squares is minimising the robust loss itself, and the
    Jacobian is the exact derivative of the rescaled residual (it passes a numerical check).
    """
    e = float(np.linalg.norm(residual))
    if e <= k:
        return residual, jacobian
    root = np.sqrt(2 * k * e - k * k)
    scale = root / e
    if jacobian is None:
        return scale * residual, None
    d_scale = (k / root) / e - root / e**2
    return scale * residual, scale * jacobian + np.outer(residual, d_scale * (residual @ jacobian) / e)


def huber_rescale_blocks(residuals: np.ndarray, jacobians: np.ndarray | None, k: float):
    """huber_rescale for each block: residuals (n, m), jacobians (n, m, d) or None.

    Only blocks beyond k change, so the common all-inlier case costs one norm.
    """
    outside = np.flatnonzero(np.linalg.norm(residuals, axis=1) > k)
    if len(outside) == 0:
        return residuals, jacobians
    residuals = residuals.copy()
    jacobians = None if jacobians is None else jacobians.copy()
    for i in outside:
        residuals[i], jacobian = huber_rescale(residuals[i], None if jacobians is None else jacobians[i], k)
        if jacobians is not None:
            jacobians[i] = jacobian
    return residuals, jacobians


def huber_whitened_norm(rescaled_norm: float, k: float) -> float:
    """The whitened norm e of a block that huber_rescale turned into norm sqrt(2 k e - k^2)."""
    return rescaled_norm if rescaled_norm <= k else (rescaled_norm**2 + k * k) / (2 * k)


@dataclass(frozen=True)
class CornerFactorSetup:
    """What the image's corner factor needs besides the variables."""

    groups: tuple[tuple[str, np.ndarray], ...]  # (link, indices of its markers)
    link_p: np.ndarray  # (n, 5, 3) each marker's 4 corners then its centre, in its link frame (m)
    depends: np.ndarray  # (5n, n_joints) bool: which joints move each point (corners and centres)
    pixels: np.ndarray  # (n, 4, 2) measured undistorted corners (px)
    sigma_px: float
    huber_k: float
    camera_matrix: np.ndarray  # K; its focal length is replaced by the variable when estimated
    estimate_focal: bool
    model_shift: bool


def corner_setup(model: RobotModel, observations: list[BoardObservation], **kwargs) -> CornerFactorSetup:
    links, link_p, depends, pixels = [], [], [], []
    for observation in observations:
        board = observation.board
        with_centres = np.concatenate([observation.board_p, observation.board_p.mean(axis=1, keepdims=True)], axis=1)
        link_p.append(transform_points(board.link_T_board, with_centres.reshape(-1, 3)).reshape(-1, 5, 3))
        links += [board.link] * len(observation.marker_ids)
        depends.append(np.tile(model.depends_on(board.link), (5 * len(observation.marker_ids), 1)))
        pixels.append(observation.pixels)
    groups = tuple((link, np.flatnonzero(np.array(links) == link)) for link in dict.fromkeys(links))
    return CornerFactorSetup(groups, np.concatenate(link_p), np.concatenate(depends),
                             np.concatenate(pixels), **kwargs)


def corner_keys(model: RobotModel, setup: CornerFactorSetup) -> list[int]:
    out = [keys.camera_key()] + [keys.joint_key(j) for j in range(len(model.joints))]
    if setup.estimate_focal:
        out.append(keys.focal_key())
    if setup.model_shift:
        out.append(keys.shift_key())
    return out


def corner_residual(setup: CornerFactorSetup, base_T_camera: np.ndarray, kinematics: Kinematics,
                    focal: float | None, shift: float, want_jacobians: bool):
    """Whitened, per-marker robustified corner residuals (8n,) and Jacobians.

    Jacobians are listed in corner_keys order: camera pose (8n, 6), one (8n, 1) per joint,
    then focal and shift when present.
    """
    camera_matrix = setup.camera_matrix.copy()
    if focal is not None:
        camera_matrix[0, 0] = camera_matrix[1, 1] = focal
    n = len(setup.pixels)
    base_p = np.empty((n, 5, 3))
    for link, index in setup.groups:
        base_p[index] = transform_points(kinematics.base_T_link[link],
                                         setup.link_p[index].reshape(-1, 3)).reshape(-1, 5, 3)
    base_p = base_p.reshape(-1, 3)
    camera_T_base = invert(base_T_camera)
    camera_p = transform_points(camera_T_base, base_p)
    pixel, d_pixel = project_with_jacobian(camera_matrix, camera_p)
    pixel = pixel.reshape(n, 5, 2)
    corners, centres = pixel[:, :4], pixel[:, 4:5]
    towards = centres - corners
    length = np.linalg.norm(towards, axis=2, keepdims=True)
    inward = towards / length
    predicted = corners + shift * inward
    residual = ((predicted - setup.pixels) / setup.sigma_px).reshape(n, 8)
    if not want_jacobians:
        return huber_rescale_blocks(residual, None, setup.huber_k)[0].ravel(), None

    # d camera_p / d [pose tangent | joints], per point. A joint turns a point about its axis,
    # which in the camera frame is the rotated axis through the rotated joint centre.
    rotation = camera_T_base[:3, :3]
    camera_axes = kinematics.base_axes @ rotation.T
    camera_origins = transform_points(camera_T_base, kinematics.base_origins)
    d_joints = _turn_rates(camera_axes, camera_origins, camera_p) * setup.depends[:, None, :]
    d_point = np.concatenate([skew_many(camera_p), -np.broadcast_to(np.eye(3), (len(camera_p), 3, 3)),
                              d_joints], axis=2)
    # Through the pinhole, written out: batched 2x3 products are slow in numpy.
    d_pix = _project_derivative(d_pixel, d_point)
    if focal is not None:
        d_pix = np.concatenate([d_pix, normalized(camera_p)[:, :, None]], axis=2)
    d_pix = d_pix.reshape(n, 5, 2, -1)
    d_corner, d_centre = d_pix[:, :4], d_pix[:, 4:5]
    # predicted = corner + shift * u, u = (centre - corner) / L: du = (I - u u^T) d(centre - corner) / L
    d_towards = d_centre - d_corner
    along = np.sum(inward[..., None] * d_towards, axis=2, keepdims=True)
    d_predicted = d_corner + shift * (d_towards - inward[..., None] * along) / length[..., None]
    d_predicted = d_predicted.reshape(n, 8, -1)
    if setup.model_shift:
        d_predicted = np.concatenate([d_predicted, inward.reshape(n, 8, 1)], axis=2)
    d_predicted /= setup.sigma_px
    residual, d_predicted = huber_rescale_blocks(residual, d_predicted, setup.huber_k)
    jacobian = d_predicted.reshape(8 * n, -1)
    return residual.ravel(), [jacobian[:, :6]] + [jacobian[:, i:i + 1] for i in range(6, jacobian.shape[1])]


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


def make_corner_factor(model: RobotModel, cache: KinematicsCache, setup: CornerFactorSetup) -> gtsam.CustomFactor:
    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        focal = values.atDouble(keys.focal_key()) if setup.estimate_focal else None
        shift = values.atDouble(keys.shift_key()) if setup.model_shift else 0.0
        residual, split = corner_residual(setup, values.atPose3(keys.camera_key()).matrix(), cache.at(values),
                                          focal, shift, jacobians is not None)
        if jacobians is not None:
            for i, block in enumerate(split):
                jacobians[i] = block
        return residual

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(8 * len(setup.pixels)), corner_keys(model, setup), error)


@dataclass(frozen=True)
class PosePriorSetup:
    """A board's PnP pose as a measurement of the chain: camera_T_board with its covariance."""

    link: str
    link_T_board: np.ndarray
    measured_camera_T_board: np.ndarray
    sqrt_information: np.ndarray  # 6x6 upper factor: whitened = sqrt_information @ error
    huber_k: float


def pose_prior_residual(setup: PosePriorSetup, base_T_camera: np.ndarray, kinematics: Kinematics,
                        joints: tuple[int, ...], want_jacobians: bool):
    """Whitened, robustified Log(measured^-1 * predicted) (6,) and Jacobians [pose, joints...]."""
    base_T_board = kinematics.base_T_link[setup.link] @ setup.link_T_board
    predicted = gtsam.Pose3(invert(base_T_camera) @ base_T_board)
    difference = gtsam.Pose3(setup.measured_camera_T_board).between(predicted)
    residual = setup.sqrt_information @ gtsam.Pose3.Logmap(difference)
    if not want_jacobians:
        return huber_rescale(residual, None, setup.huber_k)[0], None
    d_log = gtsam.Pose3.LogmapDerivative(difference)
    # Perturbing the camera on the right moves the predicted board by -Ad(predicted^-1) in its tangent.
    d_pose = -d_log @ predicted.inverse().AdjointMap()
    # A joint turns everything downstream about a line (axis, origin) of the base frame: that twist,
    # carried into the board frame, is the board's tangent motion per radian.
    base_twists = kinematics.base_twists()[list(joints)]
    d_joints = d_log @ gtsam.Pose3(invert(base_T_board)).AdjointMap() @ base_twists.T
    jacobian = setup.sqrt_information @ np.concatenate([d_pose, d_joints], axis=1)
    residual, jacobian = huber_rescale(residual, jacobian, setup.huber_k)
    return residual, [jacobian[:, :6]] + [jacobian[:, 6 + i:7 + i] for i in range(d_joints.shape[1])]


def make_pose_prior_factor(model: RobotModel, cache: KinematicsCache, setup: PosePriorSetup) -> gtsam.CustomFactor:
    joints = model.joints_to(setup.link)
    factor_keys = [keys.camera_key()] + [keys.joint_key(j) for j in joints]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        residual, split = pose_prior_residual(setup, values.atPose3(keys.camera_key()).matrix(), cache.at(values),
                                              joints, jacobians is not None)
        if jacobians is not None:
            for i, block in enumerate(split):
                jacobians[i] = block
        return residual

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(6), factor_keys, error)


def joint_limit_residual(angle: float, lower: float, upper: float, sigma: float) -> tuple[float, float]:
    """Hinge (angle outside [lower, upper]) / sigma and its derivative; zero inside the range."""
    if angle < lower:
        return (angle - lower) / sigma, 1.0 / sigma
    if angle > upper:
        return (angle - upper) / sigma, 1.0 / sigma
    return 0.0, 0.0


def make_joint_limit_factor(j: int, lower: float, upper: float, sigma: float) -> gtsam.CustomFactor:
    key = keys.joint_key(j)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        value, slope = joint_limit_residual(values.atDouble(key), lower, upper, sigma)
        if jacobians is not None:
            jacobians[0] = np.array([[slope]])
        return np.array([value])

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [key], error)

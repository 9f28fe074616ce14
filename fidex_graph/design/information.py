"""Steps 3 and 4 of the design (fidex_graph.design.layout): the views, and what each candidate
board tells about the joints in each of them.

Views are drawn as the simulated scenes draw them (fidex_graph.synthetic.scenes). A candidate's
markers count in a view when the board faces the camera within `max_view_angle_deg`, each marker is
in the image, spans at least `detect_px` and no link mesh hides its centre. Its information is J^T J
of the whitened corner residuals at the true state (fidex_graph.graph.factors, as
fidex_graph.graph.crlb) over camera pose, joints and the corner shift; `figures` turns a layout's
summed information into each joint's Cramér-Rao bound per view.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import trimesh

from fidex_graph.design.settings import Candidate, DesignSettings
from fidex_graph.graph.factors import corner_residual, corner_setup
from fidex_graph.model.exoskeleton import BoardSpec, ExoskeletonSpec
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert, transform_points
from fidex_graph.synthetic.scenes import sample_angles, sample_camera_pose
from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.board_visibility import board_marker_pixels, cos_view_angle
from fidex_graph.vision.camera import CameraIntrinsics

WEAK_PRIOR_SIGMA_RAD = 10.0  # as the estimator's weak joint prior: keeps unobserved joints finite


@dataclass(frozen=True)
class View:
    angles: np.ndarray  # (n,) rad
    base_T_camera: np.ndarray  # 4x4 (m)


def sample_views(robot: Robot, settings: DesignSettings) -> list[View]:
    """Camera poses and joint angles as the simulated scenes draw them (fidex_graph.synthetic.scenes)."""
    rng = np.random.default_rng([settings.seed, 1])
    bare = replace(robot, spec=ExoskeletonSpec(settings.dictionary, ()))  # above the mount: links only
    return [View(sample_angles(bare, rng), sample_camera_pose(robot, rng, settings.distance_m, (30.0, 65.0), False))
            for _ in range(settings.views)]


def view_camera(settings: DesignSettings) -> CameraIntrinsics:
    return CameraIntrinsics.pinhole(settings.focal_px, *settings.image_size)


class Occluders:
    """Every link mesh, for rays from the camera at a view's pose (embree when trimesh has it)."""

    def __init__(self, robot: Robot, meshes: dict[str, trimesh.Trimesh]):
        self.robot = robot
        self.meshes = meshes

    def hidden(self, view: View, base_p_targets: np.ndarray) -> np.ndarray:
        """(N,) bool: which points (base frame, m) a link hides from the camera (3 mm short of them)."""
        eye = view.base_T_camera[:3, 3]
        offsets = base_p_targets - eye
        distance = np.linalg.norm(offsets, axis=1)
        directions = offsets / distance[:, None]
        out = np.zeros(len(base_p_targets), bool)
        poses = self.robot.model.link_poses(view.angles)
        for link, mesh in self.meshes.items():
            link_T_base = invert(poses[link])
            origins = np.tile(link_T_base[:3, :3] @ eye + link_T_base[:3, 3], (len(directions), 1))
            hits, rays, _ = mesh.ray.intersects_location(origins, directions @ link_T_base[:3, :3].T,
                                                         multiple_hits=False)
            if len(rays):
                near = np.linalg.norm(hits - origins[rays], axis=1) < distance[rays] - 0.003
                out[rays[near]] = True
        return out


def information(robot: Robot, views: list[View], options: list[Candidate], occluders: Occluders,
                settings: DesignSettings) -> np.ndarray:
    """(V, C, d, d) Fisher information of each candidate's seen markers in each view, over camera
    pose (6), joints (n) and the corner shift (1); zero where a candidate is not seen."""
    model = robot.model
    camera = view_camera(settings)
    boards = [c.board(f"c{k}", tuple(range(c.grid * c.grid)), settings) for k, c in enumerate(options)]
    d = 6 + len(model.joints) + 1
    out = np.zeros((len(views), len(options), d, d))
    cos_limit = np.cos(np.radians(settings.max_view_angle_deg))
    for v, view in enumerate(views):
        poses = model.link_poses(view.angles)
        camera_T_base = invert(view.base_T_camera)
        seen = []
        for k, board in enumerate(boards):
            camera_T_board = camera_T_base @ poses[board.link] @ board.link_T_board
            if cos_view_angle(camera_T_board) < cos_limit:
                continue
            pixels = board_marker_pixels(board, camera_T_board, camera)
            big = [board.ids.index(i) for i, p in pixels.items() if np.linalg.norm(p[1] - p[0]) >= settings.detect_px
                   and np.linalg.norm(p[3] - p[0]) >= settings.detect_px]
            if big:
                seen.append((k, big, np.array([pixels[board.ids[m]] for m in big])))
        if not seen:
            continue
        centres = np.concatenate([transform_points(poses[boards[k].link] @ boards[k].link_T_board,
                                                   boards[k].marker_corners()[markers].mean(axis=1))
                                  for k, markers, _ in seen])
        hidden = occluders.hidden(view, centres)
        start = 0
        for k, markers, pixels in seen:
            visible = ~hidden[start:start + len(markers)]
            start += len(markers)
            if visible.any():
                out[v, k] = _board_information(robot, boards[k], np.array(markers)[visible], pixels[visible], view,
                                               camera, settings)
    return out


def _board_information(robot: Robot, board: BoardSpec, markers: np.ndarray, pixels: np.ndarray, view: View,
                       camera: CameraIntrinsics, settings: DesignSettings) -> np.ndarray:
    """J^T J of the corners of `markers` (indices into the board) seen at `pixels` (m, 4, 2)."""
    observation = BoardObservation(board, tuple(board.ids[m] for m in markers), board.marker_corners()[markers],
                                   pixels)
    setup = corner_setup(robot.model, [observation], sigma_px=settings.corner_sigma_px, huber_k=np.inf,
                         camera_matrix=camera.camera_matrix, estimate_focal=False, model_shift=True)
    _, jacobian = corner_residual(setup, view.base_T_camera, robot.model.kinematics(view.angles), None, 0.0, True)
    jacobian = jacobian.reshape(-1, jacobian.shape[-1])
    return jacobian.T @ jacobian


@dataclass(frozen=True)
class Figures:
    """How well a layout observes the joints over the views."""

    joint_bound_deg: np.ndarray  # (V, n) each joint's Cramér-Rao bound in each view (deg)
    observable_deg: float

    @property
    def all_observable(self) -> float:
        """Share of views in which every joint's bound is under observable_deg."""
        return float(np.mean(np.all(self.joint_bound_deg < self.observable_deg, axis=1)))

    @property
    def median_bound_deg(self) -> float:
        """Median bound over every view and joint (deg); an unobserved joint counts at its weak prior."""
        return float(np.median(self.joint_bound_deg))

    @property
    def geometric_mean_bound_deg(self) -> float:
        """exp of the mean log bound over every view and joint (deg): unlike the median, it still
        moves when most joints are unobserved in most views."""
        return float(np.exp(np.mean(np.log(self.joint_bound_deg))))

    def per_joint_observable(self) -> np.ndarray:
        return np.mean(self.joint_bound_deg < self.observable_deg, axis=0)

    def per_joint_median_deg(self) -> np.ndarray:
        return np.median(self.joint_bound_deg, axis=0)

    def key(self) -> tuple[float, float]:
        """Larger is better: share of all-observable views, then a smaller geometric-mean bound."""
        return self.all_observable, -self.geometric_mean_bound_deg


def figures(info: np.ndarray, chosen: list[int], joints: int, settings: DesignSettings) -> Figures:
    """The bounds of the layout made of candidates `chosen` (indices into info's axis 1)."""
    total = info[:, chosen].sum(axis=1)
    prior = np.zeros(total.shape[-1])
    prior[:6] = 1e-12  # the camera: free, but never exactly singular
    prior[6:6 + joints] = 1 / WEAK_PRIOR_SIGMA_RAD**2
    prior[-1] = 1e-12
    covariance = np.linalg.inv(total + np.diag(prior))
    sigmas = np.sqrt(np.maximum(np.diagonal(covariance, axis1=1, axis2=2)[:, 6:6 + joints], 0.0))
    return Figures(np.degrees(sigmas), settings.observable_deg)

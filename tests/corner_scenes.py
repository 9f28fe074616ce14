"""Corner-level synthetic frames: projected ground-truth corners with Gaussian noise.

Fast (no rendering), and the noise is exactly the estimator's corner model, so its reported
sigmas can be checked against its errors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.vision.board_observation import BoardObservation, group_by_board
from fidex_graph.vision.detection import MarkerDetection
from fidex_graph.solve.cameras import CameraView
from fidex_graph.synthetic.scenes import Scene, project_corners, sample_camera_ring, sample_scene


@dataclass(frozen=True)
class CornerFrame:
    scene: Scene
    observations: list[BoardObservation]
    encoders: dict[str, float]  # readings = truth - true offset (+ noise)
    true_offsets: np.ndarray  # rad


def corner_frame(robot, seed: int, noise_px: float = 0.0, encoder_noise_rad: float = 0.0,
                 offset_scale_rad: float = 0.03, min_markers_per_board: int = 0, **scene_args) -> CornerFrame:
    rng = np.random.default_rng(seed)
    scene = sample_scene(robot, rng, **scene_args)
    observations = _observed(robot, scene, rng, noise_px, min_markers_per_board)
    offsets = rng.normal(scale=offset_scale_rad, size=len(scene.angles))
    readings = scene.angles - offsets + rng.normal(scale=encoder_noise_rad, size=len(scene.angles)) \
        if encoder_noise_rad else scene.angles - offsets
    return CornerFrame(scene, observations, dict(zip(robot.model.joint_names, readings.tolist())), offsets)


def _observed(robot, scene: Scene, rng, noise_px: float, min_markers_per_board: int = 0) -> list[BoardObservation]:
    """The scene's projected corners with Gaussian noise (px), grouped by board."""
    corners = project_corners(robot, scene)
    detections = [MarkerDetection(i, c + rng.normal(scale=noise_px, size=c.shape)) for i, c in corners.items()]
    return [o for o in group_by_board(robot.spec, detections, scene.camera) if len(o.marker_ids) >= min_markers_per_board]


@dataclass(frozen=True)
class CornerViews:
    """One instant seen by several cameras (sample_camera_ring), each hiding its own boards."""

    scenes: list[Scene]  # one per camera, the same angles
    views: list[CameraView]  # named cam0, cam1, ...
    encoders: dict[str, float]  # readings = truth - true offset
    true_offsets: np.ndarray  # rad


def corner_views(robot, seed: int, count: int = 2, noise_px: float = 0.0, hidden: tuple[tuple[str, ...], ...] = (),
                 offset_scale_rad: float = 0.03) -> CornerViews:
    """`count` cameras 90 degrees apart on one seeded instant; `hidden[k]`: the boards camera k cannot see."""
    rng = np.random.default_rng(seed)
    first = sample_scene(robot, rng)
    poses = sample_camera_ring(robot, rng, first.base_T_camera, count)
    hidden = tuple(hidden) + ((),) * (count - len(hidden))
    scenes = [Scene(first.angles, pose, first.camera, tuple(boards)) for pose, boards in zip(poses, hidden)]
    views = [CameraView(f"cam{k}", _observed(robot, scene, rng, noise_px), scene.camera,
                        (scene.camera.width, scene.camera.height)) for k, scene in enumerate(scenes)]
    offsets = rng.normal(scale=offset_scale_rad, size=len(first.angles))
    return CornerViews(scenes, views, dict(zip(robot.model.joint_names, (first.angles - offsets).tolist())), offsets)


def sees_every_link(robot, frame: CornerFrame) -> bool:
    return {o.board.link for o in frame.observations} == set(robot.model.links)


def frame_where(robot, predicate, start_seed: int = 0, **kwargs) -> CornerFrame:
    """The first seeded frame (from start_seed) satisfying predicate(robot, frame)."""
    for seed in range(start_seed, start_seed + 500):
        frame = corner_frame(robot, seed, **kwargs)
        if predicate(robot, frame):
            return frame
    raise AssertionError("no such frame in 500 seeds")


def angle_errors(estimate, scene: Scene, names) -> np.ndarray:
    return np.array([estimate.joints[n] for n in names]) - scene.angles


def camera_error_m(estimate, scene: Scene) -> float:
    return float(np.linalg.norm(estimate.base_T_camera[:3, 3] - scene.base_T_camera[:3, 3]))

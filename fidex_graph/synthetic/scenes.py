"""Synthetic scenes: the robot's fiducial boards at known joint angles, seen by a known camera.

A `Scene` is ground truth (angles, camera pose, intrinsics, deliberately hidden boards).
`project_corners` gives the ideal pixel corners of every marker the camera can see;
`render_scene` draws a photo-like BGR image of the same scene, so a detector run on the
image can be scored against `project_corners`.

Frames: everything is in the robot base frame (m). The camera frame is OpenCV's (x right,
y down, z forward). A "world" frame shares the base origin with z against gravity: it equals
the base frame for an upright robot and is the base frame turned over (a rotation of pi
about base x) for a robot hanging from a ceiling.

Pixels follow OpenCV: pixel (0, 0) has its centre at coordinate (0, 0), so an image spans
[-0.5, width - 0.5] x [-0.5, height - 0.5]. Rendering happens at `supersample` times the
resolution, where hi-res pixel X has its centre at low-res coordinate (X + 0.5) / s - 0.5.
Only the board outlines and markers are drawn: the robot's own links occlude nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist

import cv2
import numpy as np

from fidex_graph.vision import board_visibility
from fidex_graph.vision.board_visibility import board_marker_pixels, cos_view_angle, faces_camera
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.model.exoskeleton import BoardSpec
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.vision.projection import project
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import axis_angle_to_matrix, invert, make_transform, transform_points

# The joint ranges scenes are drawn from, the arm's front and the point cameras look at are the
# robot's (robot.toml: working_range_rad, workspace).
LOOK_AT_JITTER_M = 0.03  # the look-at point moves uniformly within +-this per base axis
AZIMUTH_FROM_FRONT_DEG = 100.0  # camera azimuth within +-this of the arm's front (robot.toml workspace.front)
ROLL_JITTER_DEG = 5.0  # camera roll about its optical axis within +-this
MIN_FACING_BOARDS = 3
MAX_SAMPLING_ATTEMPTS = 10_000
NEAR_PLANE_M = 0.02  # boards with a corner nearer than this to the camera plane are not drawn
TICKS_PER_TURN = 4096  # STS3215 encoder resolution
BACKLASH_DEG = 0.5  # free play between motor and link, either way
ARM_OFFSET_SIGMA_DEG = 2.0  # calibration drift per arm joint
GRIPPER_OFFSET_MAX_RAD = 0.8  # half-turn homing can leave the gripper this far off


class SceneError(ValueError):
    """A scene cannot be sampled or rendered as asked."""


@dataclass(frozen=True)
class Scene:
    angles: np.ndarray  # (n_joints,) true joint angles (rad), model order
    base_T_camera: np.ndarray  # 4x4 camera pose in the robot base frame (m), OpenCV camera frame
    camera: CameraIntrinsics
    hidden_boards: tuple[str, ...] = ()  # boards deliberately occluded (not drawn, not projected)

    def __post_init__(self):
        if np.shape(self.base_T_camera) != (4, 4):
            raise SceneError("base_T_camera must be a 4x4 transform")
        if not isinstance(self.hidden_boards, tuple):
            raise SceneError("hidden_boards must be a tuple of board names")


# ---------------------------------------------------------------- sampling


def world_T_base(upside_down: bool) -> np.ndarray:
    """Base pose (4x4) in the gravity-aligned world frame sharing its origin (z up)."""
    if not upside_down:
        return np.eye(4)
    return make_transform(axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), np.pi), np.zeros(3))


def working_range(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper joint angles (rad, model order) to sample from: robot.toml's working ranges
    within the URDF limits."""
    return robot.facts.working_lower_rad.copy(), robot.facts.working_upper_rad.copy()


def _base_p_keypoints(robot: Robot, angles: np.ndarray) -> np.ndarray:
    """Every moving link's origin and every board centre (N, 3) in the base frame (m) at joint angles (rad)."""
    poses = robot.model.link_poses(angles)
    links = [pose[:3, 3] for link, pose in poses.items() if link != robot.model.root]
    boards = [(poses[board.link] @ board.link_T_board)[:3, 3] for board in robot.spec.boards]
    return np.array(links + boards)


def is_above_mount(robot: Robot, angles: np.ndarray) -> bool:
    """Whether every moving link origin and board centre is on the arm's side of its mounting plane
    (robot.toml's mounting_plane_z)."""
    return bool(np.all(_base_p_keypoints(robot, angles)[:, 2] > robot.facts.mounting_plane_z))


def sample_angles(robot: Robot, rng: np.random.Generator) -> np.ndarray:
    """Joint angles (rad) uniform in the working range, resampled until the arm is above its mount."""
    lower, upper = working_range(robot)
    for _ in range(MAX_SAMPLING_ATTEMPTS):
        angles = rng.uniform(lower, upper)
        if is_above_mount(robot, angles):
            return angles
    raise SceneError(f"no joint angles above the mount in {MAX_SAMPLING_ATTEMPTS} draws")


def _look_at(base_p_eye: np.ndarray, base_p_target: np.ndarray, base_up: np.ndarray, roll: float) -> np.ndarray:
    """base_T_camera (4x4, m) for an OpenCV camera at `base_p_eye` looking at `base_p_target`.

    `base_up` (unit, base frame) is the direction that appears up in the image before the
    camera turns by `roll` (rad) about its optical axis.
    """
    z = base_p_target - base_p_eye
    z /= np.linalg.norm(z)
    x = np.cross(z, base_up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    base_R_camera = np.stack([x, y, z], axis=1) @ axis_angle_to_matrix(np.array([0.0, 0.0, 1.0]), roll)
    return make_transform(base_R_camera, base_p_eye)


def sample_camera_pose(robot: Robot, rng: np.random.Generator, distance_range: tuple[float, float],
                       elevation_deg_range: tuple[float, float], upside_down: bool,
                       azimuth_deg: float | None = None) -> np.ndarray:
    """base_T_camera (4x4, m): on a sphere around a jittered look-at point (the robot's workspace
    centre), on the arm's front side, above the mounting plane.

    Distance (m) and elevation above the mounting plane (deg) are uniform in their ranges;
    the image's up is the world's up, so a ceiling-mounted arm appears upside down. The azimuth
    (deg from the arm's front, counter-clockwise seen from above) is drawn within
    +-AZIMUTH_FROM_FRONT_DEG unless `azimuth_deg` sets it.
    """
    target = robot.facts.base_p_workspace + rng.uniform(-LOOK_AT_JITTER_M, LOOK_AT_JITTER_M, 3)
    distance = rng.uniform(*distance_range)
    elevation = np.radians(rng.uniform(*elevation_deg_range))
    azimuth = np.radians(rng.uniform(-AZIMUTH_FROM_FRONT_DEG, AZIMUTH_FROM_FRONT_DEG) if azimuth_deg is None
                         else azimuth_deg)
    roll = np.radians(rng.uniform(-ROLL_JITTER_DEG, ROLL_JITTER_DEG))
    horizontal = _turned_about_z(robot.facts.base_front, azimuth)  # azimuth 0 is in front of the arm
    eye = target + distance * (np.cos(elevation) * horizontal + np.array([0.0, 0.0, np.sin(elevation)]))
    base_up = world_T_base(upside_down)[2, :3]  # the world z axis in the base frame
    return _look_at(eye, target, base_up, roll)


def camera_azimuth_deg(robot: Robot, base_T_camera: np.ndarray) -> float:
    """Where a camera stands around the arm: the azimuth (deg, counter-clockwise from the arm's front
    seen from above) of its position about the workspace centre."""
    horizontal = base_T_camera[:3, 3] - robot.facts.base_p_workspace
    front = robot.facts.base_front
    return float(np.degrees(np.arctan2(front[0] * horizontal[1] - front[1] * horizontal[0],
                                       front[0] * horizontal[0] + front[1] * horizontal[1])))


CAMERA_SPACING_DEG = 90.0  # the azimuth between neighbouring cameras of sample_camera_ring


def sample_camera_ring(robot: Robot, rng: np.random.Generator, base_T_first: np.ndarray, count: int, *,
                       spacing_deg: float = CAMERA_SPACING_DEG,
                       distance_range: tuple[float, float] = (0.45, 0.8),
                       elevation_deg_range: tuple[float, float] = (30.0, 65.0),
                       upside_down: bool = False) -> list[np.ndarray]:
    """`count` camera poses (4x4, m) spread in azimuth around the arm: `base_T_first`, then cameras
    `spacing_deg` apart on alternate sides of it, the first step towards the arm's front (so two
    cameras both look at the arm's working side), each with its own drawn distance, elevation,
    roll and look-at jitter (sample_camera_pose's ranges)."""
    if count < 1:
        raise SceneError(f"a camera ring needs at least one camera, not {count}")
    first = camera_azimuth_deg(robot, base_T_first)
    towards_front = -1.0 if first > 0 else 1.0
    poses = [np.array(base_T_first, float)]
    for k in range(1, count):
        step = (k + 1) // 2 * (1 if k % 2 else -1) * towards_front
        poses.append(sample_camera_pose(robot, rng, distance_range, elevation_deg_range, upside_down,
                                        azimuth_deg=first + step * spacing_deg))
    return poses


def _turned_about_z(base_direction: np.ndarray, angle: float) -> np.ndarray:
    """A horizontal direction (3,) turned by `angle` (rad) about base z."""
    x, y = base_direction[0], base_direction[1]
    return np.array([np.cos(angle) * x - np.sin(angle) * y, np.sin(angle) * x + np.cos(angle) * y, 0.0])


DEFAULT_FOCAL_PX = 900.0  # the scenes' camera at 1280x720...
DEFAULT_DISTANCE_M = (0.45, 0.8)  # ...at these distances from the arm


def scene_camera(width: int = 1280, height: int = 720) -> CameraIntrinsics:
    """The scenes' default camera, at another image size with the focal length scaled by the width."""
    return CameraIntrinsics.pinhole(DEFAULT_FOCAL_PX * width / 1280, width, height)


def sample_scene(robot: Robot, rng: np.random.Generator, camera: CameraIntrinsics | None = None, *,
                 distance_range: tuple[float, float] = (0.45, 0.8),
                 elevation_deg_range: tuple[float, float] = (30.0, 65.0),
                 hidden_boards: tuple[str, ...] = (), upside_down: bool = False) -> Scene:
    """A random scene with at least MIN_FACING_BOARDS boards facing the camera.

    Hidden boards count towards that minimum (they are there, only occluded), so asking to
    hide most boards still terminates. `upside_down` mounts the robot on a ceiling: the
    camera keeps its place relative to the robot but sees the world's up as up.
    """
    camera = scene_camera() if camera is None else camera
    unknown = set(hidden_boards) - {board.name for board in robot.spec.boards}
    if unknown:
        raise SceneError(f"hidden_boards names unknown boards: {sorted(unknown)}")
    for _ in range(MAX_SAMPLING_ATTEMPTS):
        angles = sample_angles(robot, rng)
        base_T_camera = sample_camera_pose(robot, rng, distance_range, elevation_deg_range, upside_down)
        scene = Scene(angles, base_T_camera, camera, tuple(hidden_boards))
        if len(facing_boards(robot, scene)) >= MIN_FACING_BOARDS:
            return scene
    raise SceneError(f"no scene with {MIN_FACING_BOARDS} facing boards in {MAX_SAMPLING_ATTEMPTS} draws")


def simulated_encoders(robot: Robot, angles: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Encoder readings (rad) of the robot's STS3215 servos at true `angles`, and the true offsets
    (true = reading + offset).

    The encoder sits on the motor side of the backlash (the link is up to BACKLASH_DEG either
    way of the motor), reads in 4096 ticks a turn, and its calibration has drifted: a few
    degrees per arm joint, up to GRIPPER_OFFSET_MAX_RAD on the gripper joint (half-turn homing).
    """
    offsets = np.radians(rng.normal(0.0, ARM_OFFSET_SIGMA_DEG, len(angles)))
    if robot.facts.gripper_joint is not None:
        offsets[robot.model.joint_index(robot.facts.gripper_joint)] = rng.uniform(-GRIPPER_OFFSET_MAX_RAD,
                                                                                   GRIPPER_OFFSET_MAX_RAD)
    motor = angles + np.radians(rng.uniform(-BACKLASH_DEG, BACKLASH_DEG, len(angles)))
    tick = 2 * np.pi / TICKS_PER_TURN
    return np.round((motor - offsets) / tick) * tick, offsets


# ---------------------------------------------------------------- geometry


def camera_T_boards(robot: Robot, scene: Scene) -> dict[str, np.ndarray]:
    """Every board's pose (4x4, m) in the camera frame, by board name."""
    return board_visibility.camera_T_boards(robot.spec, robot.model, scene.base_T_camera, scene.angles)


def facing_boards(robot: Robot, scene: Scene) -> tuple[str, ...]:
    """Boards (hidden or not) that face the camera with at least one marker fully in the image."""
    poses = camera_T_boards(robot, scene)
    return tuple(board.name for board in robot.spec.boards
                 if faces_camera(poses[board.name]) and board_marker_pixels(board, poses[board.name], scene.camera))


def project_corners(robot: Robot, scene: Scene) -> dict[int, np.ndarray]:
    """Ground truth: marker id -> (4, 2) pixel corners (OpenCV corner order, through the camera's
    distortion; the scenes' cameras have none) of every visible marker.

    Visible: on a board that faces the camera and is not hidden, in front of the camera and
    fully inside the image. Occlusion by other boards is not modelled here.
    """
    poses = camera_T_boards(robot, scene)
    out = {}
    for board in robot.spec.boards:
        if board.name not in scene.hidden_boards and faces_camera(poses[board.name]):
            out.update(board_marker_pixels(board, poses[board.name], scene.camera))
    return out


def project_object_corners(spec: ObjectSpec, base_T_object: np.ndarray, base_T_camera: np.ndarray,
                           camera: CameraIntrinsics) -> dict[int, np.ndarray]:
    """Ground truth, as project_corners: marker id -> (4, 2) pixels of the object's visible markers
    (on boards facing the camera, in front of it, fully inside the image; no occlusion)."""
    camera_T_object = invert(base_T_camera) @ base_T_object
    out = {}
    for board in spec.boards:
        camera_T_board = camera_T_object @ board.link_T_board
        if faces_camera(camera_T_board):
            out.update(board_marker_pixels(board, camera_T_board, camera))
    return out


# ---------------------------------------------------------------- rendering


@dataclass(frozen=True)
class BoardRaster:
    """One board drawn into a low-res pixel box [u0, u1) x [v0, v1) of the image."""

    u0: int
    v0: int
    coverage: np.ndarray  # (v1 - v0, u1 - u0) float32, fraction of each pixel the board covers
    paper: np.ndarray  # same shape, covered fraction that is white paper (not ink)


def _board_H_texture(board_p_top_left: np.ndarray, texel_m: float) -> np.ndarray:
    """board_H_texture (3x3): texture pixel (col, row) centre to board-plane (x, y) in metres.

    Texel (0, 0) spans [-0.5, 0.5]^2, so texture coordinate (-0.5, -0.5) lands on the
    texture's top-left corner as printed, `board_p_top_left`; rows run towards board -y.
    """
    x0, y0 = board_p_top_left[0], board_p_top_left[1]
    return np.array([[texel_m, 0.0, x0 + 0.5 * texel_m], [0.0, -texel_m, y0 - 0.5 * texel_m], [0.0, 0.0, 1.0]])


def _hires_H_lowres(supersample: int, u0: int, v0: int) -> np.ndarray:
    """3x3 map from low-res pixel coordinates to hi-res coordinates of a box starting at (u0, v0)."""
    s = float(supersample)
    offset = (s - 1.0) / 2.0
    return np.array([[s, 0.0, offset - s * u0], [0.0, s, offset - s * v0], [0.0, 0.0, 1.0]])


def _pixel_box(pixels: np.ndarray, camera: CameraIntrinsics) -> tuple[int, int, int, int] | None:
    """Integer pixel box (u0, v0, u1, v1) covering pixels (N, 2), clipped to the image; None if empty."""
    u0 = max(int(np.floor(pixels[:, 0].min() + 0.5)), 0)
    v0 = max(int(np.floor(pixels[:, 1].min() + 0.5)), 0)
    u1 = min(int(np.floor(pixels[:, 0].max() + 0.5)) + 1, camera.width)
    v1 = min(int(np.floor(pixels[:, 1].max() + 0.5)) + 1, camera.height)
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


def _warp_into(texture: np.ndarray, canvas_H_texture: np.ndarray, canvas: np.ndarray) -> None:
    """Paint `texture` onto `canvas` (both float32) in place, point-sampled at canvas pixel centres.

    Only the sub-rectangle the texture lands on is warped, which keeps many small markers cheap.
    """
    rows, cols = texture.shape
    texture_corners = np.array([[-0.5, -0.5, 1.0], [cols - 0.5, -0.5, 1.0],
                                [cols - 0.5, rows - 0.5, 1.0], [-0.5, rows - 0.5, 1.0]])
    landed = texture_corners @ canvas_H_texture.T
    landed = landed[:, :2] / landed[:, 2:3]
    x0 = max(int(np.floor(landed[:, 0].min())), 0)
    y0 = max(int(np.floor(landed[:, 1].min())), 0)
    x1 = min(int(np.ceil(landed[:, 0].max())) + 1, canvas.shape[1])
    y1 = min(int(np.ceil(landed[:, 1].max())) + 1, canvas.shape[0])
    if x1 <= x0 or y1 <= y0:
        return
    patch_H_texture = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ canvas_H_texture
    cv2.warpPerspective(texture, patch_H_texture, (x1 - x0, y1 - y0), dst=canvas[y0:y1, x0:x1],
                        flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_TRANSPARENT)


def _marker_texture(dictionary: cv2.aruco.Dictionary, marker_id: int) -> np.ndarray:
    """The marker as printed, one texel per module including its one-module black border (float32, 0 ink, 1 paper)."""
    modules = dictionary.markerSize + 2
    return cv2.aruco.generateImageMarker(dictionary, marker_id, modules, borderBits=1).astype(np.float32) / 255.0


def rasterize_board(board: BoardSpec, camera_T_board: np.ndarray, camera: CameraIntrinsics,
                    dictionary: cv2.aruco.Dictionary, supersample: int) -> BoardRaster | None:
    """Anti-aliased coverage and paper fractions of the board's cut square and markers.

    Drawn at `supersample` x resolution by the exact homography of the board plane and
    averaged down (INTER_AREA over s x s blocks). None when the board is off-image or
    reaches behind the camera.
    """
    camera_p_outline = transform_points(camera_T_board, board.outline_corners())
    if np.any(camera_p_outline[:, 2] < NEAR_PLANE_M):
        return None
    box = _pixel_box(project(camera.camera_matrix, camera_p_outline), camera)
    if box is None:
        return None
    u0, v0, u1, v1 = box
    lowres_H_board = camera.camera_matrix @ camera_T_board[:3, [0, 1, 3]]
    hires_H_board = _hires_H_lowres(supersample, u0, v0) @ lowres_H_board
    shape = (supersample * (v1 - v0), supersample * (u1 - u0))
    coverage, paper = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
    white = np.ones((1, 1), np.float32)
    outline_H = hires_H_board @ _board_H_texture(board.outline_corners()[0], board.outline)
    _warp_into(white, outline_H, coverage)
    _warp_into(white, outline_H, paper)
    modules = dictionary.markerSize + 2
    for marker_id, board_p_corners in zip(board.ids, board.marker_corners()):
        marker_H = hires_H_board @ _board_H_texture(board_p_corners[0], board.marker_length / modules)
        _warp_into(_marker_texture(dictionary, marker_id), marker_H, paper)
    size = (u1 - u0, v1 - v0)
    return BoardRaster(u0, v0, cv2.resize(coverage, size, interpolation=cv2.INTER_AREA),
                       cv2.resize(paper, size, interpolation=cv2.INTER_AREA))


def _background(camera: CameraIntrinsics, exposure: float, rng: np.random.Generator) -> np.ndarray:
    """A table-like BGR uint8 image: a random tinted grey under a lighting gradient, with smooth blotches and grain.

    Built at 1/8 resolution and upsampled, since it holds nothing finer than that. Capped well
    below white so a white board always stands out from it.
    """
    coarse = (max(camera.width // 8, 2), max(camera.height // 8, 2))
    colour = rng.uniform(60.0, 160.0) * rng.uniform(0.8, 1.1, 3)
    u = np.linspace(-1.0, 1.0, coarse[0])[None, :]
    v = np.linspace(-1.0, 1.0, coarse[1])[:, None]
    direction = rng.uniform(0.0, 2.0 * np.pi)
    light = 1.0 + rng.uniform(0.0, 0.35) * (np.cos(direction) * u + np.sin(direction) * v)
    blotches = cv2.resize(rng.uniform(-0.2, 0.2, (4, 6)), coarse, interpolation=cv2.INTER_CUBIC)
    grain = cv2.resize(rng.uniform(-0.06, 0.06, (45, 80)), coarse, interpolation=cv2.INTER_CUBIC)
    shade = (light + blotches + grain)[:, :, None]
    small = np.clip(shade * (exposure * colour), 0.0, 210.0).astype(np.uint8)
    return cv2.resize(small, (camera.width, camera.height), interpolation=cv2.INTER_CUBIC)


def _board_levels(cos_angle: float, exposure: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """BGR intensities (0..255) of the board's paper and ink: Lambert-like shading times a random gain and tint."""
    brightness = exposure * rng.uniform(0.8, 1.0) * (0.6 + 0.4 * max(cos_angle, 0.0))
    tint = rng.uniform(0.93, 1.0, 3)
    paper = 250.0 * brightness * tint
    ink = paper * rng.uniform(0.04, 0.15) + rng.uniform(5.0, 20.0)
    return paper.astype(np.float32), ink.astype(np.float32)


def _composite(image: np.ndarray, raster: BoardRaster, paper_bgr: np.ndarray, ink_bgr: np.ndarray) -> None:
    """Lay the board over `image` (BGR uint8) in place with its coverage as alpha."""
    rows, cols = raster.coverage.shape
    view = image[raster.v0:raster.v0 + rows, raster.u0:raster.u0 + cols]
    alpha, paper = raster.coverage[:, :, None], raster.paper[:, :, None]
    blended = view * (1.0 - alpha) + alpha * ink_bgr + paper * (paper_bgr - ink_bgr)
    view[...] = np.clip(blended + 0.5, 0.0, 255.0).astype(np.uint8)


def _add_sensor_noise(image: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    """`image` (uint8) plus zero-mean noise of `std` (intensity levels), saturated to uint8.

    Each pixel draws a random byte and maps it through a 256-entry table of Gaussian
    quantiles: a Gaussian truncated at 2.9 sigma, several times cheaper than
    rng.standard_normal at this size.
    """
    quantiles = NormalDist(0.0, std)
    table = np.array([round(quantiles.inv_cdf((k + 0.5) / 256.0)) for k in range(256)], np.int16)
    draws = np.frombuffer(rng.bytes(image.size), np.uint8).reshape(image.shape)
    return cv2.add(image, cv2.LUT(draws, table.reshape(1, 256)), dtype=cv2.CV_8U)


def render_scene(robot: Robot, scene: Scene, rng: np.random.Generator, *, blur_sigma_px: float = 0.6,
                 noise_std: float = 2.0, supersample: int = 4,
                 objects: Sequence[tuple[ObjectSpec, np.ndarray]] = ()) -> np.ndarray:
    """A photo-like BGR uint8 image (height, width, 3) of the scene's facing, unhidden boards, and
    of the facing boards of `objects` ((spec, base_T_object) pairs) too.

    Boards are drawn far to near so nearer ones occlude farther ones; blur (sigma in px) and
    additive sensor noise (std in intensity units) are applied to the whole image.
    """
    camera = scene.camera
    if camera.has_distortion:
        raise SceneError("render_scene draws through an ideal pinhole; the camera has distortion")
    if supersample < 1:
        raise SceneError("supersample must be a positive integer")
    exposure = rng.uniform(0.7, 1.0)
    image = _background(camera, exposure, rng)
    poses = camera_T_boards(robot, scene)
    drawn = [(board, poses[board.name]) for board in robot.spec.boards if board.name not in scene.hidden_boards]
    for spec, base_T_object in objects:
        camera_T_object = invert(scene.base_T_camera) @ base_T_object
        drawn += [(board, camera_T_object @ board.link_T_board) for board in spec.boards]
    drawn = [(board, pose) for board, pose in drawn if faces_camera(pose)]
    drawn.sort(key=lambda entry: -np.linalg.norm(entry[1][:3, 3]))
    for board, camera_T_board in drawn:
        paper_bgr, ink_bgr = _board_levels(cos_view_angle(camera_T_board), exposure, rng)
        raster = rasterize_board(board, camera_T_board, camera, robot.spec.dictionary, supersample)
        if raster is not None:
            _composite(image, raster, paper_bgr, ink_bgr)
    if blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), blur_sigma_px)
    if noise_std > 0:
        image = _add_sensor_noise(image, noise_std, rng)
    return image

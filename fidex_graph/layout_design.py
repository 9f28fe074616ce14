"""Designing an exoskeleton: where on an arm's links to put the boards so every joint is observed.

The steps, each a function below:

1. Board sizes from the dictionary and the camera: a marker must span `min_marker_px` at the
   farthest working distance, so marker_length = min_marker_px * distance / focal; link boards
   are `link_grid` markers a side, the root's `root_grid` (it also fixes the camera).
2. Candidates: the flat regions of each link's mesh (trimesh's coplanar facets, largest first),
   a board centred on each and lifted along the facet's normal until its square clears the link
   by `standoff_m`; kept when the link comes within `max_gap_m` under most of the square (a
   mount can reach it) and, turned through the joints on either side over their working range,
   neither neighbour link comes within `sweep_clearance_m` of the board. The root also gets
   boards lying on the table beside the base.
3. Views: camera poses and joint angles drawn as the simulated scenes draw them
   (fidex_graph.synthetic.scenes: a sphere of views around the arm's front, over its working ranges).
   A candidate's markers count in a view when the board faces the camera within
   `max_view_angle_deg`, each marker is in the image, spans at least `detect_px` and no link
   mesh hides its centre (ray cast against every link at that pose).
4. Information: per view and candidate, J^T J of the whitened corner residuals at the true state
   (fidex_graph.graph.factors, as fidex_graph.graph.crlb): over camera pose, joints and the corner shift, so
   a layout's information in a view is the sum over its boards, and the Cramér-Rao bound of each
   joint follows from one inverse.
5. Choice: one board per link, by coordinate ascent from each link's most-seen candidate and
   from random layouts, the best end kept:
   maximise the share of views with every joint observable (bound under `observable_deg`), then
   minimise the geometric mean of the joint bounds over all views and joints (the median stops
   moving once most joints are unobserved in most views).

Frames and units as everywhere: metres, radians, 4x4 `parent_T_child`, OpenCV camera frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
import trimesh

from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.board_visibility import board_marker_pixels, cos_view_angle
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.model.exoskeleton import DEFAULT_MARGIN_M, BoardSpec, ExoskeletonSpec
from fidex_graph.graph.factors import corner_residual, corner_setup
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import DEFAULT_DISTANCE_M, sample_angles, sample_camera_pose
from fidex_graph.model.transforms import invert, make_transform, transform_points

SQUARE_SAMPLES = 7  # rays per side of a board square when fitting it to its link
SURFACE_SPACING_M = 0.0015  # neighbour meshes are sampled this densely for the sweep check
SWEEP_STEP_RAD = 0.05
FACETS_PER_LINK = 24  # the largest flat regions tried on each link
SAME_CANDIDATE_M, SAME_CANDIDATE_DEG = 0.008, 10.0  # closer than both: one candidate
TABLE_DIRECTIONS_DEG = (-135.0, -90.0, -45.0, 45.0, 90.0, 135.0)  # root boards on the table, from the front
TABLE_GAP_M = 0.003  # a table board's square keeps this far from the root link's footprint (a mount reaches it)
WEAK_PRIOR_SIGMA_RAD = 10.0  # as the estimator's weak joint prior: keeps unobserved joints finite
BOARD_THICKNESS_M = 0.002  # the printed board, behind its face
RESTARTS = 12  # random starting layouts of the choice, beside the most-seen one


class DesignError(ValueError):
    """No layout can be designed as asked."""


@dataclass(frozen=True)
class DesignSettings:
    dictionary: str = "DICT_6X6_250"
    focal_px: float = 900.0  # the camera the boards are sized and the views rendered for
    image_size: tuple[int, int] = (1280, 720)
    distance_m: tuple[float, float] = DEFAULT_DISTANCE_M  # camera distances of the views; sizes use the far end
    min_marker_px: float = 16.0  # a marker spans at least this at the far distance
    detect_px: float = 12.0  # markers under this are lost (docs/detector.md)
    max_view_angle_deg: float = 65.0  # boards seen more obliquely are lost (docs/detector.md)
    link_grid: int = 3  # markers a side on a link's board
    root_grid: int = 6  # markers a side on the root's board
    standoff_m: float = 0.0015  # the board square's clearance over its link
    # A mount can reach the link where it is within max_gap_m of the square; at least this share of
    # the square must be (the published SO-100 boards overhang their links: 10-33 % lie within 10 mm).
    max_gap_m: float = 0.010
    supported_share: float = 0.15
    sweep_clearance_m: float = 0.002  # neighbours turned through their range keep this far from the board
    views: int = 1000
    corner_sigma_px: float = 0.5
    observable_deg: float = 1.0  # a joint is observable in a view when its bound is under this
    seed: int = 0

    def __post_init__(self):
        if self.min_marker_px <= 0 or self.focal_px <= 0 or self.views < 1:
            raise DesignError("min_marker_px, focal_px and views must be positive")
        if not 0 < self.distance_m[0] <= self.distance_m[1]:
            raise DesignError("distance_m must be (near, far) with 0 < near <= far")
        if self.link_grid < 1 or self.root_grid < 1:
            raise DesignError("link_grid and root_grid must be at least 1")
        if not (self.dictionary.startswith("DICT_") and hasattr(cv2.aruco, self.dictionary)):
            raise DesignError(f"{self.dictionary!r} is not an OpenCV predefined ArUco dictionary (e.g. DICT_6X6_250)")

    @property
    def marker_length(self) -> float:
        """Marker side (m), rounded up to 0.1 mm."""
        return math.ceil(self.min_marker_px * self.distance_m[1] / self.focal_px * 1e4 - 1e-9) / 1e4

    def board_shape(self, grid: int) -> tuple[float, float, float]:
        """(marker_length, marker_separation, outline) of a grid x grid board (m)."""
        marker = self.marker_length
        separation = round(marker / 10, 6)
        return marker, separation, grid * (marker + separation) - separation + 2 * DEFAULT_MARGIN_M


@dataclass(frozen=True)
class Candidate:
    link: str
    link_T_board: np.ndarray  # 4x4 (m)
    grid: int
    origin: str  # where it came from, for the printout: "facet 3", "table -90 deg"

    def board(self, name: str, ids: tuple[int, ...], settings: DesignSettings) -> BoardSpec:
        marker, separation, outline = settings.board_shape(self.grid)
        return BoardSpec(name, self.link, self.grid, self.grid, marker, separation, ids, self.link_T_board, outline)


# ---------------------------------------------------------------- candidates


def _square_points(half: float, count: int = SQUARE_SAMPLES) -> np.ndarray:
    """(count^2, 3) points on a square of half side `half` in its plane z = 0, edges included."""
    s = np.linspace(-half, half, count)
    u, v = np.meshgrid(s, s)
    return np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)


def _in_plane_axis(points: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The unit direction (3,) of largest spread of `points` (N, 3) within the plane of `normal`."""
    centred = points - points.mean(axis=0)
    flat = centred - np.outer(centred @ normal, normal)
    _, _, rows = np.linalg.svd(flat, full_matrices=False)
    axis = rows[0] - (rows[0] @ normal) * normal
    if np.linalg.norm(axis) < 1e-9:  # a degenerate facet: any in-plane direction
        axis = np.cross(normal, [1.0, 0.0, 0.0] if abs(normal[0]) < 0.9 else [0.0, 1.0, 0.0])
    return axis / np.linalg.norm(axis)


def _frame(centre: np.ndarray, normal: np.ndarray, x_axis: np.ndarray) -> np.ndarray:
    """link_T_board with the board's z along `normal` and x along `x_axis` (both unit, orthogonal)."""
    return make_transform(np.stack([x_axis, np.cross(normal, x_axis), normal], axis=1), centre)


def fit_to_link(link_T_board: np.ndarray, half: float, mesh: trimesh.Trimesh, settings: DesignSettings
                ) -> np.ndarray | None:
    """The board moved along its normal until its square clears `mesh` by `standoff_m`, or None
    when the link lies in front of it, or too little of the square has the link within reach."""
    points = _square_points(half)
    normal = link_T_board[:3, 2]
    far = 0.5  # m: rays start this far in front of the square, well outside any link
    origins = transform_points(link_T_board, points) + far * normal
    hits, rays, _ = mesh.ray.intersects_location(origins, np.tile(-normal, (len(points), 1)), multiple_hits=False)
    if len(rays) == 0:
        return None
    height = np.full(len(points), -np.inf)
    height[rays] = far - np.linalg.norm(hits - origins[rays], axis=1)  # surface height over the square's plane
    board_p = transform_points(invert(link_T_board), mesh.vertices)
    over = np.all(np.abs(board_p[:, :2]) <= half, axis=1)
    top = max(height.max(), board_p[over, 2].max() if over.any() else -np.inf)
    lift = top + settings.standoff_m
    gaps = lift - height
    if np.mean(gaps <= settings.max_gap_m) < settings.supported_share:
        return None
    out = link_T_board.copy()
    out[:3, 3] += lift * normal
    return out


def facet_candidates(link: str, mesh: trimesh.Trimesh, grid: int, settings: DesignSettings) -> list[Candidate]:
    """Boards on the link's largest flat regions, each fitted to the link (see fit_to_link)."""
    half = settings.board_shape(grid)[2] / 2
    order = np.argsort(mesh.facets_area)[::-1][:FACETS_PER_LINK]
    out = []
    for k in order:
        faces = mesh.facets[k]
        normal = mesh.facets_normal[k]
        areas = mesh.area_faces[faces]
        centre = (mesh.triangles_center[faces] * areas[:, None]).sum(axis=0) / areas.sum()
        x_axis = _in_plane_axis(mesh.vertices[np.unique(mesh.faces[faces])], normal)
        fitted = fit_to_link(_frame(centre, normal, x_axis), half, mesh, settings)
        if fitted is not None:
            out.append(Candidate(link, fitted, grid, f"facet {len(out)}"))
    return out


def side_candidates(link: str, mesh: trimesh.Trimesh, grid: int, settings: DesignSettings) -> list[Candidate]:
    """Boards facing each of the link frame's six axis directions, on a grid of places over the
    link's extent across that direction, each fitted to the link (see fit_to_link)."""
    half = settings.board_shape(grid)[2] / 2
    low, high = mesh.bounds
    out = []
    for axis in range(3):
        a, b = [k for k in range(3) if k != axis]
        places = [np.unique(np.clip(np.arange(low[k] + half, high[k] - half + 1e-9, half), None, None))
                  if high[k] - low[k] > 2 * half else np.array([(low[k] + high[k]) / 2]) for k in (a, b)]
        for sign in (1.0, -1.0):
            normal = np.zeros(3)
            normal[axis] = sign
            x_axis = np.zeros(3)
            x_axis[a] = 1.0
            if np.cross(normal, x_axis) @ np.eye(3)[b] < 0:
                x_axis = -x_axis  # keep every side's frame right-handed with y along +b
            for pa in places[0]:
                for pb in places[1]:
                    centre = np.zeros(3)
                    centre[axis], centre[a], centre[b] = (high if sign > 0 else low)[axis], pa, pb
                    fitted = fit_to_link(_frame(centre, normal, x_axis), half, mesh, settings)
                    if fitted is not None:
                        out.append(Candidate(link, fitted, grid, f"side {'+' if sign > 0 else '-'}{'xyz'[axis]}"))
    return out


def table_candidates(root: str, mesh: trimesh.Trimesh, front: np.ndarray, plane_z: float, grid: int,
                     settings: DesignSettings) -> list[Candidate]:
    """Boards lying face up on the table (root z = plane_z, the mounting plane) around the root link,
    `standoff_m` above it, turned to face the root."""
    half = settings.board_shape(grid)[2] / 2
    footprint = mesh.vertices[:, :2]
    centre = footprint.mean(axis=0)
    out = []
    for angle in np.radians(TABLE_DIRECTIONS_DEG):
        c, s = np.cos(angle), np.sin(angle)
        direction = np.array([c * front[0] - s * front[1], s * front[0] + c * front[1]])
        # Far enough out that the square's inner half clears the footprint's extent along `direction`.
        reach = np.max((footprint - centre) @ direction)
        position = centre + (reach + TABLE_GAP_M + half) * direction
        y_axis = np.array([-direction[0], -direction[1], 0.0])  # printed "up" points at the base
        x_axis = np.cross(y_axis, [0.0, 0.0, 1.0])
        link_T_board = make_transform(np.stack([x_axis, y_axis, [0.0, 0.0, 1.0]], axis=1),
                                      np.array([position[0], position[1], plane_z + settings.standoff_m]))
        out.append(Candidate(root, link_T_board, grid, f"table {np.degrees(angle):+.0f} deg"))
    return out


def _distinct(candidates: list[Candidate]) -> list[Candidate]:
    kept: list[Candidate] = []
    for candidate in candidates:
        if not any(np.linalg.norm(candidate.link_T_board[:3, 3] - k.link_T_board[:3, 3]) < SAME_CANDIDATE_M
                   and candidate.link_T_board[:3, 2] @ k.link_T_board[:3, 2] > np.cos(np.radians(SAME_CANDIDATE_DEG))
                   for k in kept):
            kept.append(candidate)
    return kept


def clears_neighbours(candidate: Candidate, robot: Robot, surfaces: dict[str, np.ndarray],
                      settings: DesignSettings) -> bool:
    """Whether the board's slab keeps `sweep_clearance_m` from the links one joint away (parent and
    children), each joint turned through its working range in SWEEP_STEP_RAD steps."""
    model = robot.model
    half = settings.board_shape(candidate.grid)[2] / 2 + settings.sweep_clearance_m
    low, high = -BOARD_THICKNESS_M - settings.sweep_clearance_m, settings.sweep_clearance_m
    lower, upper = robot.facts.working_lower_rad, robot.facts.working_upper_rad
    path = model.joints_to(candidate.link)
    pairs = [(j, model.joints[j].parent) for j in path[-1:]]  # the joint above and the parent body
    pairs += [(j, joint.child) for j, joint in enumerate(model.joints) if joint.parent == candidate.link]
    for j, neighbour in pairs:
        if neighbour not in surfaces:
            continue
        points = _near_the_orbit(model, j, candidate, neighbour, surfaces[neighbour],
                                 np.hypot(half, half) + abs(low))
        for angle in np.arange(lower[j], upper[j] + SWEEP_STEP_RAD / 2, SWEEP_STEP_RAD):
            angles = np.zeros(len(model.joints))
            angles[j] = angle
            poses = model.link_poses(angles)
            board_T_neighbour = invert(poses[candidate.link] @ candidate.link_T_board) @ poses[neighbour]
            p = transform_points(board_T_neighbour, points)
            if np.any((np.abs(p[:, 0]) <= half) & (np.abs(p[:, 1]) <= half) & (p[:, 2] >= low) & (p[:, 2] <= high)):
                return False
    return True


def _near_the_orbit(model, j: int, candidate: Candidate, neighbour: str, link_p: np.ndarray,
                    radius: float) -> np.ndarray:
    """The neighbour's points (its frame) that can come within `radius` of the board's centre as
    joint j turns: turning about the axis keeps each point's distance from it and its place along it."""
    joint = model.joints[j]
    poses = model.link_poses(np.zeros(len(model.joints)))
    child_T = invert(poses[joint.child])  # the axis is joint.axis through the child's origin, in its frame
    centre = transform_points(child_T @ poses[candidate.link] @ candidate.link_T_board, np.zeros((1, 3)))[0]
    points = transform_points(child_T @ poses[neighbour], link_p)

    def cylinder(p):
        along = p @ joint.axis
        return along, np.linalg.norm(p - np.outer(along, joint.axis), axis=1)

    (centre_along,), (centre_out,) = cylinder(centre[None])
    along, out = cylinder(points)
    return link_p[np.hypot(along - centre_along, out - centre_out) <= radius]


def surface_points(mesh: trimesh.Trimesh, rng: np.random.Generator) -> np.ndarray:
    """The mesh's vertices and points spread over its surface about SURFACE_SPACING_M apart (N, 3)."""
    count = int(2 * mesh.area / SURFACE_SPACING_M**2)  # random points: twice as many leave few gaps wider
    points, _ = trimesh.sample.sample_surface(mesh, count, seed=int(rng.integers(2**31)))
    return np.concatenate([mesh.vertices, points])


def candidates(robot: Robot, meshes: dict[str, trimesh.Trimesh],
               settings: DesignSettings) -> dict[str, list[Candidate]]:
    """link -> its candidate boards (see the module docstring); links without a mesh get none."""
    rng = np.random.default_rng(settings.seed)
    surfaces = {link: surface_points(mesh, rng) for link, mesh in meshes.items()}
    out = {}
    for link in robot.model.links:
        if link not in meshes or robot.model.body_of(link) != link:
            continue
        root = link == robot.model.root
        grid = settings.root_grid if root else settings.link_grid
        found = _distinct(facet_candidates(link, meshes[link], grid, settings)
                          + side_candidates(link, meshes[link], grid, settings))
        if root:
            found += table_candidates(link, meshes[link], robot.facts.base_front, robot.facts.mounting_plane_z, grid,
                                      settings)
        if root:  # nothing of a board on the root may reach below its mounting plane
            found = [c for c in found if transform_points(c.link_T_board, _square_points(
                settings.board_shape(grid)[2] / 2, 2))[:, 2].min() >= robot.facts.mounting_plane_z]
        out[link] = [c for c in found if clears_neighbours(c, robot, surfaces, settings)]
    return out


# ---------------------------------------------------------------- views and information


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


@dataclass(frozen=True)
class Design:
    spec: ExoskeletonSpec
    chosen: dict[str, Candidate]  # link -> its board's candidate
    figures: Figures
    considered: dict[str, int]  # link -> candidates that passed the checks


def choose(info: np.ndarray, groups: dict[str, list[int]], joints: int, settings: DesignSettings) -> dict[str, int]:
    """One candidate index per link: coordinate ascent on Figures.key from each link's most-seen
    candidate and from RESTARTS random choices (seeded), the best end kept."""
    seen = np.count_nonzero(np.abs(info).sum(axis=(2, 3)) > 0, axis=0)
    rng = np.random.default_rng([settings.seed, 2])
    starts = [{link: max(options, key=lambda k: seen[k]) for link, options in groups.items()}]
    starts += [{link: int(rng.choice(options)) for link, options in groups.items()} for _ in range(RESTARTS)]
    ends = [_ascend(info, groups, joints, settings, start) for start in starts]
    return max(ends, key=lambda end: end[1])[0]


def _ascend(info, groups, joints, settings, chosen: dict[str, int]) -> tuple[dict[str, int], tuple[float, float]]:
    """Change one link's board at a time while that improves the key; the end and its key."""
    best = figures(info, list(chosen.values()), joints, settings).key()
    improved = True
    while improved:
        improved = False
        for link, options in groups.items():
            for k in options:
                trial = {**chosen, link: k}
                key = figures(info, list(trial.values()), joints, settings).key()
                if key > best:
                    best, chosen, improved = key, trial, True
    return chosen, best


def design_layout(robot: Robot, meshes: dict[str, trimesh.Trimesh], settings: DesignSettings = DesignSettings(),
                  progress=lambda stage, done, total: None) -> Design:
    """The layout (see the module docstring). `robot` needs no boards (its spec is ignored)."""
    found = candidates(robot, meshes, settings)
    empty = [link for link, options in found.items() if not options]
    if empty:
        raise DesignError(f"no board fits on {', '.join(empty)} (no flat region that clears its neighbours)")
    progress("candidates", 1, 1)
    options = [c for link in found for c in found[link]]
    groups, start = {}, 0
    for link, listed in found.items():
        groups[link] = list(range(start, start + len(listed)))
        start += len(listed)
    views = sample_views(robot, settings)
    occluders = Occluders(robot, meshes)
    info = np.concatenate([information(robot, views[i:i + 25], options, occluders, settings)
                           for i in _chunks(len(views), 25, progress)])
    chosen = choose(info, groups, len(robot.model.joints), settings)
    spec = layout_spec(robot, {link: options[k] for link, k in chosen.items()}, settings)
    return Design(spec, {link: options[k] for link, k in chosen.items()},
                  figures(info, list(chosen.values()), len(robot.model.joints), settings),
                  {link: len(listed) for link, listed in found.items()})


def _chunks(total: int, size: int, progress):
    for start in range(0, total, size):
        yield start
        progress("views", min(start + size, total), total)


def layout_spec(robot: Robot, chosen: dict[str, Candidate], settings: DesignSettings) -> ExoskeletonSpec:
    """The chosen boards as a spec: named after their links, ids from 0, the root's board first."""
    order = [link for link in robot.model.links if link in chosen]
    needed = sum(chosen[link].grid ** 2 for link in order)
    available = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, settings.dictionary)).bytesList.shape[0]
    if needed > available:
        raise DesignError(f"the boards need {needed} ids; {settings.dictionary} has {available}")
    boards, next_id = [], 0
    for link in order:
        count = chosen[link].grid ** 2
        boards.append(chosen[link].board(_board_name(robot, link), tuple(range(next_id, next_id + count)), settings))
        next_id += count
    return ExoskeletonSpec(settings.dictionary, tuple(boards))


def _board_name(robot: Robot, link: str) -> str:
    """A link's board is named after the link, without a trailing "_link"."""
    return link[:-len("_link")] if link.endswith("_link") else link


def evaluate_spec(robot: Robot, spec: ExoskeletonSpec, meshes: dict[str, trimesh.Trimesh],
                  settings: DesignSettings = DesignSettings()) -> Figures:
    """The same figures for a given layout, on the same views (its boards as they are)."""
    info = information(robot, sample_views(robot, settings), [_FixedCandidate(board) for board in spec.boards],
                       Occluders(robot, meshes), settings)
    return figures(info, list(range(len(spec.boards))), len(robot.model.joints), settings)


@dataclass(frozen=True)
class _FixedCandidate:
    """A board of a given spec standing in for a Candidate."""

    spec_board: BoardSpec

    @property
    def grid(self) -> int:
        return self.spec_board.rows

    def board(self, name: str, ids: tuple[int, ...], settings: DesignSettings) -> BoardSpec:
        return self.spec_board

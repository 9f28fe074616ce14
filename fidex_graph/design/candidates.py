"""Step 2 of the design (fidex_graph.design.layout): the boards each link could carry.

The flat regions of each link's mesh (trimesh's coplanar facets, largest first), a board centred on
each and lifted along the facet's normal until its square clears the link by `standoff_m`; kept when
the link comes within `max_gap_m` under most of the square (a mount can reach it) and, turned
through the joints on either side over their working range, neither neighbour link comes within
`sweep_clearance_m` of the board. The root also gets boards lying on the table beside the base.
"""

from __future__ import annotations

import numpy as np
import trimesh

from fidex_graph.design.settings import Candidate, DesignSettings
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert, make_transform, transform_points

SQUARE_SAMPLES = 7  # rays per side of a board square when fitting it to its link
SURFACE_SPACING_M = 0.0015  # neighbour meshes are sampled this densely for the sweep check
SWEEP_STEP_RAD = 0.05
FACETS_PER_LINK = 24  # the largest flat regions tried on each link
SAME_CANDIDATE_M, SAME_CANDIDATE_DEG = 0.008, 10.0  # closer than both: one candidate
TABLE_DIRECTIONS_DEG = (-135.0, -90.0, -45.0, 45.0, 90.0, 135.0)  # root boards on the table, from the front
TABLE_GAP_M = 0.003  # a table board's square keeps this far from the root link's footprint (a mount reaches it)
BOARD_THICKNESS_M = 0.002  # the printed board, behind its face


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

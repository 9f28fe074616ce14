"""Printable mounts: one per board, holding the printed board at exactly its spec pose on its link.

A mount is built in its board's frame (origin at the grid centre, x right, y up as printed, z
out of the printed face; exoskeleton.toml):

- a plate whose front face is the board plane z = 0, with a recess the cut board lies in:
  the board's outline plus `recess_clearance` each side, `sheet_thickness` deep, so the
  printed face lies in the board plane. Nothing of the mount is in front of that plane;
- a body filling the space between the plate and the link along one approach axis: a grid
  of columns, each from the plate's front (for the board's -z) or from the plate's far edge
  (for an in-plane axis, when the link is beside the board, as the SO-100's shoulder and
  base boards have it) until it meets the link. The axis is the one whose columns meet the
  link over the largest area within `reach`;
- a back that meets the link: each column stops `link_clearance` short of the link, in the
  true (normal) distance. The columns' ends are the link's surface as seen along the axis,
  grown by a ball of that radius (a grey-scale dilation of the first-hit depth map), so the
  back is the link's own surface at that gap and the mount seats in one place only; the link
  solid is then subtracted from it with manifold3d to be sure nothing is left inside it.

Links one joint away are swept through that joint's range and the space they pass is kept
clear the same way, so a mount never stops a joint. A mount on the root link is trimmed to
the robot's side of its mounting plane (the table the base stands on: robot.toml's
mounting_plane_z, base z = 0 for the SO-100).

Growing the link by a ball is done on the depth map because exact Minkowski sums of the
SO-100's links took 3-13 s each here, and a union of translated copies of the link leaves
thin fins of it uncovered (it touched the mount at 3 um on the upper arm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import manifold3d
import numpy as np
import trimesh
from numpy.lib.stride_tricks import sliding_window_view

from fidex_graph.model.exoskeleton import BoardSpec
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.model.transforms import invert
from fidex.printables.depth_map import first_crossings
from fidex.printables.solids import SolidError, box, closed_solid, solid_or_reason, to_trimesh, transform

# Approach axes: board axis index and sign, in order of preference when they tie.
APPROACH_AXES = {"-z": (2, -1), "+x": (0, +1), "-x": (0, -1), "+y": (1, +1), "-y": (1, -1)}
SURVEY_PITCH_M = 0.002  # column spacing when choosing the approach axis
SAMPLES_PER_CELL = 2  # depth samples per cell side, cell edges included
# A neighbouring link is swept through its joint's range in steps of this: a corner 0.1 m from
# the axis cuts its chords between steps by 0.1 * 0.05^2 / 8 = 31 um, inside the clearance.
SWEEP_STEP_RAD = 0.05
# Merging coplanar and nearly coplanar triangles moves no surface by more than this (m): the
# upper arm's mount goes from 126k to 12k triangles.
SIMPLIFY_TOLERANCE_M = 1e-6
PLANE_LIFT_M = 1e-6  # a root link's mount is trimmed this far above its mounting plane (m)


@dataclass(frozen=True)
class MountDesign:
    rim: float = 0.003  # plate border around the recess (m)
    plate_thickness: float = 0.003  # plate depth behind the board plane, where the link leaves room (m)
    recess_clearance: float = 0.0003  # the recess is the board's outline plus this on every side (m)
    sheet_thickness: float = 0.0002  # recess depth: the printed sheet's thickness, paper plus glue (m)
    link_clearance: float = 0.0003  # least gap between mount and link or a moving neighbour (m)
    reach: float = 0.015  # the body may reach this far beyond the plate to meet the link (m)
    side_depth: float = 0.008  # depth behind the board plane of a body that meets the link beside the board (m)
    column_pitch: float = 0.00025  # spacing of the columns (m)
    min_wall: float = 0.0006  # columns shorter than this (beside the recess floor) are left out (m)

    def __post_init__(self):
        for name in ("rim", "plate_thickness", "recess_clearance", "sheet_thickness", "link_clearance", "reach",
                     "side_depth", "column_pitch", "min_wall"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MountDesign.{name} must be positive")
        if self.sheet_thickness >= self.plate_thickness:
            raise ValueError("MountDesign.sheet_thickness must be less than plate_thickness")

    def recess_half(self, board: BoardSpec) -> float:
        """Half the recess side (m)."""
        return board.outline / 2 + self.recess_clearance

    def plate_half(self, board: BoardSpec) -> float:
        """Half the plate side (m)."""
        return self.recess_half(board) + self.rim


@dataclass(frozen=True)
class Mount:
    board: BoardSpec
    design: MountDesign
    solid: manifold3d.Manifold = field(repr=False)  # in the board frame (m)
    approach: str  # the approach axis in the board frame, a key of APPROACH_AXES
    contact_area: float  # cross-section of the columns that end at the link (m^2)
    dropped_volume: float  # loose pieces the link cut off, left out (m^3)

    def mesh_in_link(self) -> trimesh.Trimesh:
        """The mount in its link's frame (m)."""
        return to_trimesh(transform(self.solid, self.board.link_T_board))


@dataclass(frozen=True)
class Neighbour:
    """A link next to the mount's link across one joint, at poses over that joint's whole range."""

    link: str
    mesh: trimesh.Trimesh = field(repr=False)  # in its own frame (m)
    poses: tuple[np.ndarray, ...] = field(repr=False)  # mount link_T_neighbour (4x4, m) at each step


def neighbours(model: RobotModel, link: str, meshes: dict[str, trimesh.Trimesh]) -> list[Neighbour]:
    """The links one joint away from `link`, swept through that joint's range in SWEEP_STEP_RAD steps."""
    out = []
    for joint in model.joints:
        if link not in (joint.parent, joint.child):
            continue
        other = joint.parent if joint.child == link else joint.child
        if other not in meshes:
            continue
        steps = int(np.ceil((joint.upper - joint.lower) / SWEEP_STEP_RAD)) + 1
        poses = [joint.parent_T_child(a) for a in np.linspace(joint.lower, joint.upper, steps)]
        out.append(Neighbour(other, meshes[other], tuple(invert(p) if joint.child == link else p for p in poses)))
    return out


# ---------------------------------------------------------------- the column grid


@dataclass(frozen=True)
class ColumnGrid:
    """Columns along one board axis: cells over (u, v), two other board axes, each from `entry`."""

    axis: str
    u_index: int  # board axis of the grid's first coordinate
    v_index: int  # board axis of the grid's second coordinate
    u_edges: np.ndarray  # (nu + 1,) cell edges (m)
    v_edges: np.ndarray  # (nv + 1,) cell edges (m)
    entry: float  # board coordinate along the axis where the columns start (m)
    block: float  # length of a column that meets nothing: the plate, or the block behind the board (m)

    @property
    def direction(self) -> np.ndarray:
        index, sign = APPROACH_AXES[self.axis]
        out = np.zeros(3)
        out[index] = sign
        return out

    @property
    def cell_area(self) -> float:
        return float(np.diff(self.u_edges).mean() * np.diff(self.v_edges).mean())

    def points(self, u: np.ndarray, v: np.ndarray, w: np.ndarray | float = 0.0) -> np.ndarray:
        """Board-frame points (..., 3) at grid coordinates u, v and distance w along the axis (m)."""
        u, v = np.broadcast_arrays(u, v)
        out = np.zeros(u.shape + (3,))
        out[..., self.u_index], out[..., self.v_index] = u, v
        out[..., APPROACH_AXES[self.axis][0]] = self.entry
        return out + np.multiply.outer(np.broadcast_to(w, u.shape), self.direction)

    def board_T_grid(self) -> np.ndarray:
        """4x4 map from grid coordinates (u, v, w) to the board frame."""
        out = np.eye(4)
        out[:3, :3] = 0.0
        out[self.u_index, 0] = out[self.v_index, 1] = 1.0
        out[:3, 2] = self.direction
        out[:3, 3] = self.points(np.array(0.0), np.array(0.0))
        return out


def column_grid(board: BoardSpec, design: MountDesign, axis: str, pitch: float) -> ColumnGrid:
    """The grid for an approach axis: over the plate for -z, over its edge-on section otherwise."""
    half = design.plate_half(board)
    index, sign = APPROACH_AXES[axis]

    def edges(lo: float, hi: float) -> np.ndarray:
        return np.linspace(lo, hi, int(np.ceil((hi - lo) / pitch - 1e-9)) + 1)

    if axis == "-z":
        return ColumnGrid(axis, 0, 1, edges(-half, half), edges(-half, half), 0.0, design.plate_thickness)
    return ColumnGrid(axis, 1 - index, 2, edges(-half, half), edges(-design.side_depth, 0.0), -sign * half, 2 * half)


@dataclass(frozen=True)
class Obstacle:
    """A closed mesh in the board frame (m) that the columns must keep clear of."""

    vertices: np.ndarray  # (N, 3)
    faces: np.ndarray  # (F, 3), outward


def _obstacle(solid: manifold3d.Manifold) -> Obstacle:
    mesh = solid.to_mesh64()
    return Obstacle(np.asarray(mesh.vert_properties)[:, :3], np.asarray(mesh.tri_verts))


def first_hits(obstacles: list[Obstacle], grid: ColumnGrid, u: np.ndarray, v: np.ndarray,
               length: float) -> np.ndarray:
    """Distance (m) along the axis from the entry plane at samples u (nu,), v (nv,) to where a
    column first enters any obstacle, within `length`: (nv, nu), inf where none, 0 where a
    column starts inside one."""
    board_T_grid = grid.board_T_grid()
    rotation, origin = board_T_grid[:3, :3], board_T_grid[:3, 3]
    right_handed = bool(np.linalg.det(rotation) > 0)
    out = np.full((len(v), len(u)), np.inf)
    for obstacle in obstacles:
        depth = first_crossings((obstacle.vertices - origin) @ rotation, obstacle.faces, u, v, length, right_handed)
        out = np.where((out == 0) | (depth == 0), 0.0, np.minimum(out, depth))
    return out


def dilate_depths(depth: np.ndarray, pitch_u: float, pitch_v: float, radius: float) -> np.ndarray:
    """The depth map (v, u) of the surface grown by a ball of `radius` (m): what a column at each
    sample may reach while keeping `radius` from every surface point the map holds."""
    ru, rv = int(np.floor(radius / pitch_u)), int(np.floor(radius / pitch_v))
    padded = np.pad(depth, ((rv, rv), (ru, ru)), constant_values=np.inf)
    out = depth - radius
    rows, cols = depth.shape
    for dv in range(-rv, rv + 1):
        for du in range(-ru, ru + 1):
            lateral = np.hypot(du * pitch_u, dv * pitch_v)
            if lateral <= radius:
                shifted = padded[rv + dv:rv + dv + rows, ru + du:ru + du + cols]
                out = np.minimum(out, shifted - np.sqrt(radius**2 - lateral**2))
    return out


def _cell_minimum(samples: np.ndarray, per_cell: int) -> np.ndarray:
    """Minimum over each cell's (per_cell + 1)^2 samples, edges included: (nv, nu) from samples
    (per_cell nv + 1, per_cell nu + 1)."""
    windows = sliding_window_view(samples, (per_cell + 1, per_cell + 1))[::per_cell, ::per_cell]
    return windows.min(axis=(-2, -1))


def _samples(edges: np.ndarray, per_cell: int, margin: float) -> tuple[np.ndarray, int]:
    """Sample positions over cells with these edges, per_cell to a cell, edges included, and
    continued by at least `margin` beyond both ends; and how many lie beyond each end."""
    step = (edges[-1] - edges[0]) / (per_cell * (len(edges) - 1))
    pad = int(np.ceil(margin / step - 1e-9))
    return edges[0] + step * np.arange(-pad, per_cell * (len(edges) - 1) + pad + 1), pad


def column_lengths(obstacles: list[Obstacle], grid: ColumnGrid, design: MountDesign, per_cell: int,
                   plane: tuple[np.ndarray, float] | None) -> tuple[np.ndarray, np.ndarray]:
    """Each cell's column length (m; 0 for none) and whether it ends at the target.

    A column runs to the target grown by the clearance when that is within the block plus
    `reach`, else only through the block; it is left out when shorter than `min_wall` (plus
    the recess depth, for columns behind the board) or when it starts below the mounting plane.
    """
    su, pad_u = _samples(grid.u_edges, per_cell, design.link_clearance)
    sv, pad_v = _samples(grid.v_edges, per_cell, design.link_clearance)
    longest = grid.block + design.reach
    # Grown by half a sample diagonal more, for surface between the samples.
    radius = design.link_clearance + np.hypot(su[1] - su[0], sv[1] - sv[0]) / 2
    depth = first_hits(obstacles, grid, su, sv, longest + radius)
    reachable = dilate_depths(depth, su[1] - su[0], sv[1] - sv[0], radius)
    cell = _cell_minimum(reachable[pad_v:len(sv) - pad_v, pad_u:len(su) - pad_u], per_cell)
    meets = cell < longest
    length = np.where(meets, cell, grid.block)
    shortest = design.min_wall + (design.sheet_thickness if grid.axis == "-z" else 0.0)
    empty = length < shortest
    if plane is not None:
        normal, offset = plane
        cu = (grid.u_edges[:-1] + grid.u_edges[1:]) / 2
        cv = (grid.v_edges[:-1] + grid.v_edges[1:]) / 2
        centres = grid.points(*np.meshgrid(cu, cv))
        empty |= centres @ normal < offset
    empty = without_pinches(empty)
    return np.where(empty, 0.0, length), meets & ~empty


def without_pinches(empty: np.ndarray) -> np.ndarray:
    """The mask with every 2x2 block whose empty cells touch only at a corner emptied whole.

    Columns that meet only along an edge make a solid that a file of positions (STL) cannot
    hold as a closed surface: their shared edge would belong to four triangles.
    """
    empty = empty.copy()
    while True:
        a, b, c, d = empty[:-1, :-1], empty[:-1, 1:], empty[1:, :-1], empty[1:, 1:]
        diagonal = (a & d & ~b & ~c) | (b & c & ~a & ~d)
        if not diagonal.any():
            return empty
        rows, cols = np.nonzero(diagonal)
        for dr in (0, 1):
            for dc in (0, 1):
                empty[rows + dr, cols + dc] = True


def terrain_solid(grid: ColumnGrid, lengths: np.ndarray) -> manifold3d.Manifold:
    """The non-empty columns as one closed mesh in the board frame, built directly, no booleans.

    Its base lies on the entry plane; its top at each cell corner is as high as the shortest
    non-empty column around it, so nothing above a cell is longer than that cell's column;
    walls stand along every edge between a column and an empty cell or the grid's border.
    Built in double precision: booleans on the columns would leave slivers where a cut runs
    through the grid's vertices, which an STL file (float32) cannot keep apart.
    """
    nv, nu = lengths.shape
    full = lengths > 0
    padded = np.pad(np.where(full, lengths, np.inf), 1, constant_values=np.inf)
    corner = np.min([padded[:-1, :-1], padded[:-1, 1:], padded[1:, :-1], padded[1:, 1:]], axis=0)
    uu, vv = np.meshgrid(grid.u_edges, grid.v_edges)  # corners (nv + 1, nu + 1)
    n = uu.size
    vertices = np.concatenate([np.stack([uu, vv, np.where(np.isfinite(corner), corner, 0.0)], -1).reshape(-1, 3),
                               np.stack([uu, vv, np.zeros_like(uu)], -1).reshape(-1, 3)])
    index = np.arange(n).reshape(nv + 1, nu + 1)
    rows, cols = np.nonzero(full)
    a, b = index[rows, cols], index[rows, cols + 1]  # a cell's corners counter-clockwise seen from +w
    c, d = index[rows + 1, cols + 1], index[rows + 1, cols]
    tops = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    faces = [tops, tops[:, ::-1] + n]
    outside = np.pad(~full, 1, constant_values=True)
    for (p, q), (dr, dc) in (((a, b), (-1, 0)), ((b, c), (0, 1)), ((c, d), (1, 0)), ((d, a), (0, -1))):
        wall = outside[rows + 1 + dr, cols + 1 + dc]
        p, q = p[wall], q[wall]
        faces += [np.stack([p, p + n, q + n], 1), np.stack([p, q + n, q], 1)]
    used, faces = np.unique(np.concatenate(faces), return_inverse=True)
    solid, reason = solid_or_reason(vertices[used], faces.reshape(-1, 3))
    if solid is None:
        raise SolidError(f"column terrain is not a solid: {reason}")
    return transform(solid, grid.board_T_grid())  # manifold3d turns the faces over for a mirroring map


# ---------------------------------------------------------------- the mount


def choose_approach(link: Obstacle, board: BoardSpec, design: MountDesign,
                    plane: tuple[np.ndarray, float] | None) -> str:
    """The approach axis along which most columns (from above the mounting plane) meet the link within reach."""
    areas = {}
    for axis in APPROACH_AXES:
        grid = column_grid(board, design, axis, SURVEY_PITCH_M)
        u, v = (grid.u_edges[:-1] + grid.u_edges[1:]) / 2, (grid.v_edges[:-1] + grid.v_edges[1:]) / 2
        depth = first_hits([link], grid, u, v, grid.block + design.reach)
        meets = (depth > 0) & np.isfinite(depth)
        if plane is not None:
            meets &= grid.points(*np.meshgrid(u, v)) @ plane[0] >= plane[1]
        areas[axis] = meets.sum() * grid.cell_area
    return max(areas, key=lambda axis: areas[axis])  # the first of equals: APPROACH_AXES' order


def _moving_obstacles(moving: list[Neighbour], board_T_link: np.ndarray) -> list[Obstacle]:
    """Every neighbour at every step of its sweep, in the board frame."""
    out = []
    for neighbour in moving:
        shape = _obstacle(closed_solid(neighbour.mesh, neighbour.link))
        for link_T_neighbour in neighbour.poses:
            board_T_neighbour = board_T_link @ link_T_neighbour
            out.append(Obstacle(shape.vertices @ board_T_neighbour[:3, :3].T + board_T_neighbour[:3, 3], shape.faces))
    return out


def board_recess(board: BoardSpec, design: MountDesign) -> manifold3d.Manifold:
    """The space the cut board lies in, in its board frame: its outline plus the recess clearance
    each side, the sheet's thickness deep, so the printed face lies in the board plane; it reaches
    1 mm out in front of that plane, so that cutting it away leaves no skin over the recess."""
    half = design.recess_half(board)
    return box((-half, -half, -design.sheet_thickness), (half, half, 0.001))


def build_mount(board: BoardSpec, link_mesh: trimesh.Trimesh, design: MountDesign = MountDesign(),
                link_T_mounting_plane: np.ndarray | None = None, moving: list[Neighbour] = ()) -> Mount:
    """The mount for `board` on its link, whose mesh is given in the link frame (m).

    `link_T_mounting_plane`: for a board on the root link, a frame whose z = 0 plane is the
    surface the robot stands on (the mount stays on its +z side); None elsewhere. `moving`:
    the links next to this one; the space they sweep over their joints' ranges is kept clear.
    """
    board_T_link = invert(board.link_T_board)
    link = transform(closed_solid(link_mesh, board.link), board_T_link)
    plane = None
    if link_T_mounting_plane is not None:
        board_T_plane = board_T_link @ link_T_mounting_plane
        plane = (board_T_plane[:3, 2], float(board_T_plane[:3, 2] @ board_T_plane[:3, 3]))
    half = design.plate_half(board)
    margin = design.reach + 2 * design.link_clearance + 0.001
    region = box((-half - margin, -half - margin, -design.side_depth - margin), (half + margin, half + margin, margin))
    near = link ^ region
    axis = choose_approach(_obstacle(near), board, design, plane)
    grid = column_grid(board, design, axis, design.column_pitch)
    obstacles = [_obstacle(near)] + _moving_obstacles(list(moving), board_T_link)
    lengths, meets = column_lengths(obstacles, grid, design, SAMPLES_PER_CELL, plane)
    body = terrain_solid(grid, lengths) - near  # the columns already keep clear: this only makes sure
    body = body - board_recess(board, design)
    if plane is not None:  # a hair above the plane, where the link's own base face may lie
        body = body.trim_by_plane(tuple(plane[0]), plane[1] + PLANE_LIFT_M)
    pieces = body.decompose()
    if not pieces:
        raise ValueError(f"board {board.name!r}: no room for a mount between the board and its link")
    kept = max(pieces, key=lambda piece: piece.volume()).simplify(SIMPLIFY_TOLERANCE_M)
    return Mount(board, design, kept, axis, float(meets.sum() * grid.cell_area),
                 float(sum(piece.volume() for piece in pieces) - max(piece.volume() for piece in pieces)))


# ---------------------------------------------------------------- files


def mount_filename(board: BoardSpec) -> str:
    return f"mount_{board.name}.stl"


def export_stl_mm(mesh: trimesh.Trimesh, path) -> None:
    """STL in millimetres, the unit slicers assume."""
    scaled = mesh.copy()
    scaled.apply_scale(1e3)
    scaled.export(str(path), file_type="stl")


# plate_T_board: a mount lies face down on the build plate (plate z up), its front face printed
# flat on the bed; a half turn about board x.
FACE_DOWN = np.diag([1.0, -1.0, -1.0, 1.0])


def build_plate_3mf(mounts: list[Mount], path, gap: float = 0.005) -> None:
    """All mounts face down in a row on one plate, as a 3MF in millimetres."""
    write_plate_3mf([(f"mount_{mount.board.name}", to_trimesh(transform(mount.solid, FACE_DOWN))) for mount in mounts],
                    path, gap)


def write_plate_3mf(parts: list[tuple[str, trimesh.Trimesh]], path, gap: float = 0.005) -> None:
    """Named meshes (m) as they are oriented, in a row `gap` (m) apart along the plate's x, each
    standing on the plate (z = 0), as a 3MF in millimetres."""
    scene = trimesh.Scene()
    x = 0.0
    for name, part in parts:
        mesh = part.copy()
        lower, upper = mesh.bounds
        mesh.apply_translation((x - lower[0], -(lower[1] + upper[1]) / 2, -lower[2]))
        x += (upper[0] - lower[0]) + gap
        mesh.apply_scale(1e3)
        scene.add_geometry(mesh, geom_name=name, node_name=name)
    scene.export(str(path), file_type="3mf")

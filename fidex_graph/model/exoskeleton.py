"""The exoskeleton spec: which fiducial board sits where on which link (exoskeleton.toml).

One source of truth for detection, estimation, simulation and printables. Board frame:
origin at the centre of the marker grid, x right and y up as printed, z out of the printed
face. Marker ids run row-major from the top-left marker; a marker's corners follow OpenCV's
order (top-left, top-right, bottom-right, bottom-left as printed). The format is documented
in docs/exoskeleton.md.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fidex_graph.model.transforms import matrix_to_rpy, transform_from_xyz_rpy, transform_points

# The published boards are cut with a 2.5 mm margin around the marker grid.
DEFAULT_MARGIN_M = 0.0025
# No printed board has more markers a side than this (the largest dictionaries have 1000 ids).
MAX_GRID_SIDE = 32


class SpecError(ValueError):
    """exoskeleton.toml is malformed or inconsistent with the robot."""


@dataclass(frozen=True)
class BoardSpec:
    name: str  # unique board name
    link: str  # URDF link the board is mounted on
    rows: int  # markers per column
    cols: int  # markers per row
    marker_length: float  # side of one marker's black square (m)
    marker_separation: float  # gap between neighbouring markers (m)
    ids: tuple[int, ...]  # dictionary ids, row-major from the top-left marker as printed
    link_T_board: np.ndarray = field(repr=False)  # 4x4 board pose in its link frame (m)
    outline: float  # side of the cut square the board is printed on (m)

    def __post_init__(self):
        if self.rows < 1 or self.cols < 1:
            raise SpecError(f"board {self.name!r}: rows and cols must be positive")
        if len(self.ids) != self.rows * self.cols:
            raise SpecError(f"board {self.name!r}: {self.rows}x{self.cols} grid needs "
                            f"{self.rows * self.cols} ids, has {len(self.ids)}")
        if self.marker_length <= 0 or self.marker_separation < 0:
            raise SpecError(f"board {self.name!r}: marker_length must be > 0 and marker_separation >= 0")
        if self.outline < max(self.grid_width, self.grid_height):
            raise SpecError(f"board {self.name!r}: outline {self.outline} m is smaller than its marker grid")

    @property
    def pitch(self) -> float:
        return self.marker_length + self.marker_separation

    @property
    def grid_width(self) -> float:
        return self.cols * self.pitch - self.marker_separation

    @property
    def grid_height(self) -> float:
        return self.rows * self.pitch - self.marker_separation

    def marker_corners(self) -> np.ndarray:
        """Board-frame corners (n_markers, 4, 3) in id order, OpenCV corner order (m)."""
        row, col = np.divmod(np.arange(len(self.ids)), self.cols)
        left = -self.grid_width / 2 + col * self.pitch
        top = self.grid_height / 2 - row * self.pitch
        right, bottom = left + self.marker_length, top - self.marker_length
        out = np.zeros((len(self.ids), 4, 3))
        out[:, :, 0] = np.stack([left, right, right, left], axis=1)
        out[:, :, 1] = np.stack([top, top, bottom, bottom], axis=1)
        return out

    def outline_corners(self) -> np.ndarray:
        """Board-frame corners (4, 3) of the cut square, same order as a marker's (m)."""
        h = self.outline / 2
        return np.array([(-h, h, 0.0), (h, h, 0.0), (h, -h, 0.0), (-h, -h, 0.0)])


@dataclass(frozen=True)
class ExoskeletonSpec:
    dictionary_name: str  # OpenCV predefined dictionary, e.g. "DICT_6X6_250"
    boards: tuple[BoardSpec, ...]

    @property
    def dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary_name))

    def board(self, name: str) -> BoardSpec:
        for board in self.boards:
            if board.name == name:
                return board
        raise KeyError(name)

    def marker_lookup(self) -> dict[int, tuple[int, int]]:
        """id -> (board index, marker index within the board)."""
        return {marker_id: (b, k) for b, board in enumerate(self.boards) for k, marker_id in enumerate(board.ids)}


def load_spec(path: Path, links: tuple[str, ...]) -> ExoskeletonSpec:
    """Read and validate exoskeleton.toml against the robot's link names."""
    return parse_spec(read_toml(path), links, source=str(path))


def read_toml(path: Path) -> dict:
    """A spec file's tables; SpecError naming the file when it cannot be read as TOML."""
    try:
        return tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as err:
        raise SpecError(f"{path}: {err or type(err).__name__}") from None


def parse_spec(data: dict, links: tuple[str, ...], source: str = "spec", body: str | None = None) -> ExoskeletonSpec:
    """The `dictionary` and `[[boards]]` of a spec file, validated. With `body`, every board is on
    that one rigid body and its table names no link (an object.toml's boards, `links` unused); else
    each board's `link` must be one of `links`."""
    dictionary_name = data.get("dictionary")
    if not isinstance(dictionary_name, str) or not dictionary_name.startswith("DICT_") \
            or not hasattr(cv2.aruco, dictionary_name):
        raise SpecError(f"{source}: dictionary {dictionary_name!r} is not an OpenCV predefined dictionary")
    dictionary_size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary_name)).bytesList.shape[0]
    entries = data.get("boards", [])
    if not isinstance(entries, list) or not all(isinstance(entry, dict) for entry in entries):
        raise SpecError(f"{source}: boards must be [[boards]] tables")
    boards = [_parse_board(entry, source, body) for entry in entries]
    if not boards:
        raise SpecError(f"{source}: no [[boards]]")
    _validate(boards, links if body is None else (body,), dictionary_size, source)
    return ExoskeletonSpec(dictionary_name, tuple(boards))


def spec_toml(spec: ExoskeletonSpec, header: str = "") -> str:
    """The spec as exoskeleton.toml text (docs/exoskeleton.md), `header` as leading comment lines;
    lengths to 0.01 um and angles to 1e-9 rad, so it reads back as the same boards."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()] + [f'dictionary = "{spec.dictionary_name}"']
    for board in spec.boards:
        lines += ["", *board_toml_lines(board, with_link=True)]
    return "\n".join(lines) + "\n"


def board_toml_lines(board: BoardSpec, with_link: bool) -> list[str]:
    """One [[boards]] table as TOML lines, to the precision spec_toml promises; `link` left out for
    a board whose file places it on one body (an object's)."""
    xyz = board.link_T_board[:3, 3]
    rpy = matrix_to_rpy(board.link_T_board[:3, :3])
    return ["[[boards]]", f'name = "{board.name}"', *([f'link = "{board.link}"'] if with_link else []),
            f"rows = {board.rows}", f"cols = {board.cols}", f"marker_length = {board.marker_length:.8g}",
            f"marker_separation = {board.marker_separation:.8g}", f"ids = [{', '.join(str(i) for i in board.ids)}]",
            f"xyz = [{', '.join(f'{v:.8f}' for v in xyz)}]", f"rpy = [{', '.join(f'{v:.9f}' for v in rpy)}]",
            f"outline = {board.outline:.8g}"]


def _parse_board(entry: dict, source: str, body: str | None) -> BoardSpec:
    name = entry.get("name", "<unnamed>")
    required = ("name", "rows", "cols", "marker_length", "marker_separation", "ids", "xyz", "rpy") \
        + (("link",) if body is None else ())
    missing = [key for key in required if key not in entry]
    if missing:
        raise SpecError(f"{source}: board {name!r} lacks {', '.join(missing)}")
    where = f"{source}: board {name!r}"
    link = entry["link"] if body is None else body
    if not isinstance(name, str) or not isinstance(link, str):
        raise SpecError(f"{where}: name and link must be strings")
    rows, cols = _whole(entry, "rows", where), _whole(entry, "cols", where)
    ids = entry["ids"]
    if not isinstance(ids, (list, tuple)) or not all(isinstance(i, int) and not isinstance(i, bool) for i in ids):
        raise SpecError(f"{where}: ids must be a list of integers")
    marker_length = length_field(entry, "marker_length", where)
    separation = length_field(entry, "marker_separation", where)
    xyz, rpy = triple_field(entry, "xyz", where), triple_field(entry, "rpy", where)
    grid = max(rows, cols) * (marker_length + separation) - separation
    outline = length_field(entry, "outline", where) if "outline" in entry else grid + 2 * DEFAULT_MARGIN_M
    try:
        return BoardSpec(name, link, rows, cols, marker_length, separation, tuple(ids),
                         transform_from_xyz_rpy(xyz, rpy), outline)
    except SpecError as err:
        raise SpecError(f"{source}: {err}") from None


def is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _whole(entry: dict, key: str, where: str) -> int:
    value = entry[key]
    if not isinstance(value, int) or isinstance(value, bool):
        raise SpecError(f"{where}: {key} must be a whole number")
    if value < 1:
        raise SpecError(f"{where}: rows and cols must be positive")
    if value > MAX_GRID_SIDE:
        raise SpecError(f"{where}: {key} {value} is more markers a side than any board has ({MAX_GRID_SIDE})")
    return value


def length_field(entry: dict, key: str, where: str) -> float:
    value = entry[key]
    if not (is_number(value) and 0 <= value <= 10):
        raise SpecError(f"{where}: {key} must be a length in metres, 0..10")
    return float(value)


def triple_field(entry: dict, key: str, where: str) -> np.ndarray:
    value = entry[key]
    if not (isinstance(value, (list, tuple)) and len(value) == 3 and all(is_number(v) for v in value)):
        raise SpecError(f"{where}: xyz and rpy need three numbers each, finite ({key} does not)")
    return np.array(value, float)


def _validate(boards: list[BoardSpec], links: tuple[str, ...], dictionary_size: int, source: str) -> None:
    names, owner = set(), {}
    for board in boards:
        if board.name in names:
            raise SpecError(f"{source}: two boards are named {board.name!r}")
        names.add(board.name)
        if board.link not in links:
            raise SpecError(f"{source}: board {board.name!r} is on unknown link {board.link!r} "
                            f"(the robot has {', '.join(links)})")
        for marker_id in board.ids:
            if not 0 <= marker_id < dictionary_size:
                raise SpecError(f"{source}: board {board.name!r}: id {marker_id} is outside the "
                                f"dictionary (0..{dictionary_size - 1})")
            if marker_id in owner:
                raise SpecError(f"{source}: id {marker_id} is on both board {owner[marker_id]!r} "
                                f"and board {board.name!r}")
            owner[marker_id] = board.name
    for i, a in enumerate(boards):
        for b in boards[i + 1:]:
            if a.link == b.link and squares_intersect(_outline_in_link(a), _outline_in_link(b)):
                raise SpecError(f"{source}: boards {a.name!r} and {b.name!r} overlap on link {a.link!r}")


def _outline_in_link(board: BoardSpec) -> np.ndarray:
    return transform_points(board.link_T_board, board.outline_corners())


def squares_intersect(a: np.ndarray, b: np.ndarray, tolerance: float = 1e-4) -> bool:
    """Whether two planar convex quads (4, 3) in one frame touch or cross (tolerance in m).

    Two convex planar polygons meet exactly when an edge of one meets the other. An edge meets
    a quad when its part within `tolerance` of the quad's plane, seen in that plane, overlaps
    the quad (separating-axis test). This treats coplanar, nearly coplanar and crossing quads
    alike.
    """
    return _an_edge_meets(a, b, tolerance) or _an_edge_meets(b, a, tolerance)


def _plane_coordinates(quad: np.ndarray, normal: np.ndarray):
    """A function taking points (N, 3) to 2D coordinates in the quad's plane."""
    u = (quad[1] - quad[0]) / np.linalg.norm(quad[1] - quad[0])
    v = np.cross(normal, u)
    return lambda points: np.stack([(points - quad[0]) @ u, (points - quad[0]) @ v], axis=1)


def _an_edge_meets(edges_of: np.ndarray, quad: np.ndarray, tolerance: float) -> bool:
    normal = np.cross(quad[1] - quad[0], quad[3] - quad[0])
    normal /= np.linalg.norm(normal)
    to_2d = _plane_coordinates(quad, normal)
    quad_2d = to_2d(quad)
    for start, end in zip(edges_of, np.roll(edges_of, -1, axis=0)):
        near = _part_near_plane(start, end, (start - quad[0]) @ normal, (end - quad[0]) @ normal, tolerance)
        if near is not None and _convex_2d_overlap(to_2d(near), quad_2d, tolerance):
            return True
    return False


def _part_near_plane(start: np.ndarray, end: np.ndarray, ds: float, de: float, tolerance: float):
    """The piece (2, 3) of segment start-end whose signed plane distances (ds at start, de at
    end, m) lie within +-tolerance, or None when there is none."""
    if abs(de - ds) < 1e-15:
        return np.array([start, end]) if abs(ds) <= tolerance else None
    t_lo, t_hi = np.sort((np.array([-tolerance, tolerance]) - ds) / (de - ds))
    t_lo, t_hi = max(t_lo, 0.0), min(t_hi, 1.0)
    if t_lo > t_hi:
        return None
    return start + np.array([[t_lo], [t_hi]]) * (end - start)


def _convex_2d_overlap(a: np.ndarray, b: np.ndarray, tolerance: float) -> bool:
    """Whether convex 2D point sets a (N, 2) and b (M, 2), each a polygon in order or a
    segment, overlap or come within `tolerance` (m) on every separating axis tested."""
    for polygon in (a, b):
        for p, q in zip(polygon, np.roll(polygon, -1, axis=0)):
            length = np.linalg.norm(q - p)
            if length < 1e-12:
                continue  # a segment shrunk to a point has no edge normal of its own
            axis = np.array([q[1] - p[1], p[0] - q[0]]) / length
            pa, pb = a @ axis, b @ axis
            if pa.max() < pb.min() - tolerance or pb.max() < pa.min() - tolerance:
                return False
    return True

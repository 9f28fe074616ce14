"""Objects that carry fiducial boards (robots/objects/<name>/object.toml): a puck, a cube, yours.

An object is one rigid body: a shape (shapes.py), boards on its flat faces and a grasp frame.
Its boards are read with the exoskeleton's own parser into an ExoskeletonSpec whose boards all
sit on the one body named after the object (`link_T_board` is then `object_T_board`), so
detection, sheets and estimation treat an object's boards as they treat a robot's. Board frame
as in exoskeleton.toml; the printed face lies in the face's plane. The format is documented in
docs/objects.md.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np

from fidex_graph.model.exoskeleton import (BoardSpec, ExoskeletonSpec, SpecError, board_toml_lines, is_number,
                                           length_field, parse_spec, read_toml, triple_field)
from fidex_graph.model.robots import Robot, robots_root
from fidex_graph.model.shapes import SHAPE_KINDS, Face, ShapeSpec
from fidex_graph.model.transforms import (invert, make_transform, matrix_to_rpy, transform_from_xyz_rpy,
                                          transform_points)

OBJECT_FILE = "object.toml"
ALL_OBJECTS = "all"  # in a list of names: every shipped object
# How far (m) a board's cut square may stand off its face's plane or hang over its edge: glue and
# print tolerances are larger, a typing mistake in xyz is larger still.
SURFACE_TOLERANCE_M = 1e-4
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*")  # a file name and a Zenoh key chunk alike


class UnknownObjectError(ValueError):
    """No object description by that name or path."""


@dataclass(frozen=True)
class GraspSpec:
    object_T_grasp: np.ndarray = field(repr=False)  # 4x4 (m): the gripper comes in along the frame's -z,
    # its jaws closing along the frame's x, on either side of the origin
    width: float  # the object's width between the jaws there (m)


@dataclass(frozen=True)
class ObjectSpec:
    name: str  # unique object name
    source: Path  # the object.toml it was read from
    fiducials: ExoskeletonSpec  # its dictionary and boards, each on the body `name`
    shape: ShapeSpec
    grasp: GraspSpec

    @property
    def boards(self) -> tuple[BoardSpec, ...]:
        return self.fiducials.boards

    def face_of(self, board: BoardSpec) -> Face:
        """The face the board lies on (the loader refuses a board that lies on none)."""
        return _board_face(board, self.shape, str(self.source))


def standing_pose(spec: ObjectSpec, base_p_xy: np.ndarray, yaw: float, table_z: float) -> np.ndarray:
    """base_T_object (4x4, m) of the object standing on its -z face on the plane z = table_z (m) at
    (x, y) (m), turned `yaw` (rad) about the vertical."""
    cos, sin = np.cos(yaw), np.sin(yaw)
    rotation = np.array([[cos, -sin, 0.0], [sin, cos, 0.0], [0.0, 0.0, 1.0]])
    return make_transform(rotation, (base_p_xy[0], base_p_xy[1], table_z + spec.shape.height / 2))


def objects_root() -> Path:
    return robots_root() / "objects"


def available_objects() -> list[str]:
    return sorted(p.name for p in objects_root().iterdir() if (p / OBJECT_FILE).is_file())


def load_object(name_or_path: str | Path) -> ObjectSpec:
    """A shipped object by name (e.g. "puck"), or any object.toml or folder holding one."""
    path = Path(name_or_path)
    if path.is_dir():
        path = path / OBJECT_FILE
    if not path.is_file():
        path = objects_root() / str(name_or_path) / OBJECT_FILE
    if not path.is_file():
        raise UnknownObjectError(f"unknown object {str(name_or_path)!r}: give a shipped object's name "
                                 f"({', '.join(available_objects())}, or {ALL_OBJECTS!r}), an {OBJECT_FILE} "
                                 f"or a folder holding one")
    return parse_object(read_toml(path), path)


def load_objects(names: str | Sequence[str], robot: Robot) -> tuple[ObjectSpec, ...]:
    """The objects named (a comma-separated string or a sequence; "all" is every shipped object),
    checked to be told apart from each other and from the robot's boards in one image: the robot's
    dictionary, and no marker id twice."""
    if isinstance(names, str):
        names = [name.strip() for name in names.split(",") if name.strip()]
    expanded = [found for name in names for found in (available_objects() if name == ALL_OBJECTS else [name])]
    objects = tuple(load_object(name) for name in expanded)
    owners = {marker_id: f"board {board.name!r} of robot {robot.name}"
              for board in robot.spec.boards for marker_id in board.ids}
    seen = set()
    for obj in objects:
        if obj.name in seen:
            raise SpecError(f"{obj.source}: object {obj.name!r} is named twice")
        seen.add(obj.name)
        if obj.fiducials.dictionary_name != robot.spec.dictionary_name:
            raise SpecError(f"{obj.source}: object {obj.name!r} uses {obj.fiducials.dictionary_name}, robot "
                            f"{robot.name} {robot.spec.dictionary_name}: one detector reads both, so they share one")
        for board in obj.boards:
            clashes = [marker_id for marker_id in board.ids if marker_id in owners]
            if clashes:
                raise SpecError(f"{obj.source}: object {obj.name!r}, board {board.name!r}: "
                                f"id{'s' if len(clashes) > 1 else ''} {', '.join(map(str, clashes))} "
                                f"{'are' if len(clashes) > 1 else 'is'} on {owners[clashes[0]]} too")
            owners.update({marker_id: f"board {board.name!r} of object {obj.name!r}" for marker_id in board.ids})
    return objects


def parse_object(data: dict, source: Path | str) -> ObjectSpec:
    """An object.toml's tables, validated (SpecError at the first problem, naming `source`)."""
    name = data.get("name")
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise SpecError(f"{source}: name {name!r} must be a word of letters, digits, _ . - (it names files and keys)")
    where = f"{source}: object {name!r}"
    fiducials = parse_spec(data, (), source=where, body=name)
    shape = _parse_shape(data.get("shape"), where)
    for board in fiducials.boards:
        _board_face(board, shape, where)
    return ObjectSpec(name, Path(source), fiducials, shape, _parse_grasp(data.get("grasp"), shape, where))


def object_toml(spec: ObjectSpec, header: str = "") -> str:
    """The object as object.toml text (docs/objects.md) that reads back as the same object."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    lines += [f'name = "{spec.name}"', f'dictionary = "{spec.fiducials.dictionary_name}"', "", "[shape]",
              f'kind = "{spec.shape.kind}"']
    if spec.shape.kind == "cylinder":
        lines += [f"radius = {spec.shape.radius:.8g}", f"height = {spec.shape.height:.8g}"]
    else:
        lines += [f"size = [{', '.join(f'{v:.8g}' for v in spec.shape.extents)}]"]
    grasp = spec.grasp.object_T_grasp
    lines += ["", "[grasp]", f"xyz = [{', '.join(f'{v:.8f}' for v in grasp[:3, 3])}]",
              f"rpy = [{', '.join(f'{v:.9f}' for v in matrix_to_rpy(grasp[:3, :3]))}]",
              f"width = {spec.grasp.width:.8g}"]
    for board in spec.boards:
        lines += ["", *board_toml_lines(board, with_link=False)]
    return "\n".join(lines) + "\n"


def _table(value, key: str, where: str, needs: tuple[str, ...]) -> dict:
    if not isinstance(value, dict):
        raise SpecError(f"{where}: no [{key}] table")
    missing = [k for k in needs if k not in value]
    if missing:
        raise SpecError(f"{where}: [{key}] lacks {', '.join(missing)}")
    return value


def _positive_length(table: dict, key: str, where: str) -> float:
    value = length_field(table, key, where)
    if value <= 0:
        raise SpecError(f"{where}: {key} must be a length in metres, more than 0")
    return value


def _parse_shape(value, where: str) -> ShapeSpec:
    kind = _table(value, "shape", where, ("kind",))["kind"]
    if kind == "cylinder":
        _table(value, "shape", where, ("radius", "height"))
        return ShapeSpec.cylinder(_positive_length(value, "radius", f"{where}: shape"),
                                  _positive_length(value, "height", f"{where}: shape"))
    if kind == "box":
        size = _table(value, "shape", where, ("size",))["size"]
        if not (isinstance(size, list) and len(size) == 3 and all(is_number(v) and 0 < v <= 10 for v in size)):
            raise SpecError(f"{where}: shape: size must be three lengths in metres (x, y, z), each more than 0 "
                            f"and up to 10")
        return ShapeSpec.box(size)
    raise SpecError(f"{where}: shape: kind {kind!r} is not one of {', '.join(SHAPE_KINDS)}")


def _parse_grasp(value, shape: ShapeSpec, where: str) -> GraspSpec:
    table = _table(value, "grasp", where, ("xyz", "rpy", "width"))
    where = f"{where}: grasp"
    xyz, rpy = triple_field(table, "xyz", where), triple_field(table, "rpy", where)
    if not shape.contains(xyz, SURFACE_TOLERANCE_M):
        raise SpecError(f"{where}: xyz {xyz.tolist()} lies outside the {shape.kind}: the jaws close on either "
                        f"side of it")
    return GraspSpec(transform_from_xyz_rpy(xyz, rpy), _positive_length(table, "width", where))


def _board_face(board: BoardSpec, shape: ShapeSpec, where: str) -> Face:
    """The face whose plane holds the board's cut square, facing out, within SURFACE_TOLERANCE_M;
    SpecError saying how far off the nearest face is when there is none."""
    corners = transform_points(board.link_T_board, board.outline_corners())
    off_plane = {}
    for face in shape.faces():
        face_p = transform_points(invert(face.object_T_face), corners)
        off_plane[face.name] = float(np.max(np.abs(face_p[:, 2])))
        if off_plane[face.name] > SURFACE_TOLERANCE_M:
            continue
        if board.link_T_board[:3, 2] @ face.object_T_face[:3, 2] < 0:
            raise SpecError(f"{where}: board {board.name!r} lies on face {face.name} printed side in: its z must "
                            f"point out of the {shape.kind}")
        overhang = face.overhang(face_p[:, :2])
        if overhang > SURFACE_TOLERANCE_M:
            raise SpecError(f"{where}: board {board.name!r} hangs {overhang * 1e3:.1f} mm over the edge of face "
                            f"{face.name} of the {shape.kind}")
        return face
    nearest = min(off_plane, key=off_plane.get)
    raise SpecError(f"{where}: board {board.name!r} lies on no flat face of the {shape.kind}: its cut square is "
                    f"{off_plane[nearest] * 1e3:.1f} mm off the plane of the nearest, {nearest}")

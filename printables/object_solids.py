"""Printable objects: each object's shape with a recess for each of its boards, at the spec's pose.

The recess is the mounts' own (mounts.board_recess: the board's outline plus the recess
clearance, the sheet's thickness deep), so a cut board lies in an object as it lies in a
mount: printed face in the board plane, which object.toml puts in the plane of a face. Built in
the object frame (docs/objects.md), in metres.
"""

from __future__ import annotations

import math

import manifold3d

from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.shapes import ShapeSpec
from fidex.printables.mounts import MountDesign, board_recess, write_plate_3mf
from fidex.printables.solids import box, to_trimesh, transform

# A cylinder is printed as the polygon inscribed in it, its chords within this of the true circle (m):
# far under a printer's 0.1 mm: 120 sides for the 28 mm puck.
CHORD_SAG_M = 1e-5


def cylinder_sides(radius: float) -> int:
    """Sides of the inscribed polygon whose chords stay within CHORD_SAG_M of the circle, a multiple
    of four so that vertices lie on the object's x and y axes (the polygon spans the full diameter there)."""
    sides = math.pi / math.acos(1 - CHORD_SAG_M / radius)  # sag = r (1 - cos(pi / n))
    return 4 * math.ceil(sides / 4)


def shape_solid(shape: ShapeSpec) -> manifold3d.Manifold:
    """The shape in its object frame, centred on the origin (m)."""
    if shape.kind == "cylinder":
        # positional: manifold3d 3.x calls the sides circular_segments, 4.x quality
        return manifold3d.Manifold.cylinder(shape.height, shape.radius, -1.0, cylinder_sides(shape.radius), True)
    half = shape.extents / 2
    return box(-half, half)


def object_solid(spec: ObjectSpec, design: MountDesign = MountDesign()) -> manifold3d.Manifold:
    """The object's shape less a recess for each board, in the object frame (m)."""
    recesses = [transform(board_recess(board, design), board.link_T_board) for board in spec.boards]
    return shape_solid(spec.shape) - manifold3d.Manifold.batch_boolean(recesses, manifold3d.OpType.Add)


def object_filename(spec: ObjectSpec) -> str:
    return f"object_{spec.name}.stl"


def sheet_filename(spec: ObjectSpec) -> str:
    return f"object_{spec.name}_boards.pdf"


def board_notes(spec: ObjectSpec, design: MountDesign) -> dict[str, list[str]]:
    """Where each board goes, as printed under it: board name -> lines."""
    return {board.name: [f"lies in the {2 * design.recess_half(board) * 1e3:.1f} mm recess "
                         f"({design.sheet_thickness * 1e3:.1f} mm deep) on face {spec.face_of(board).name} of "
                         f"{object_filename(spec)}"] for board in spec.boards}


def build_objects_plate(solids: dict[str, manifold3d.Manifold], path) -> None:
    """Every object standing on its -z face (the shipped ones' bare face) in a row, as a 3MF in mm."""
    write_plate_3mf([(f"object_{name}", to_trimesh(solid)) for name, solid in solids.items()], path)

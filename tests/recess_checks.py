"""Measurements of a board's recess in a printed solid (a mount or an object), from its mesh as the
STL file holds it, in metres, in the frame the board's `link_T_board` is given in."""

import manifold3d
import numpy as np
import trimesh

from fidex_graph.model.exoskeleton import BoardSpec
from fidex_graph.model.transforms import invert
from fidex.printables.mounts import MountDesign
from fidex.printables.solids import to_manifold, transform

MM = 1e-3


def check_front_face_is_the_board_plane(mesh: trimesh.Trimesh, board: BoardSpec, design: MountDesign) -> None:
    """Nothing stands in front of the board plane, and the rim around the recess lies in it
    within 0.05 mm, and the recess floor lies the sheet's thickness behind it."""
    normal, origin = board.link_T_board[:3, 2], board.link_T_board[:3, 3]
    height = (mesh.vertices - origin) @ normal  # signed distance from the spec plane (m)
    assert height.max() < 0.05 * MM
    facing = mesh.face_normals @ normal > 0.9999
    on_plane = np.all(np.abs(height[mesh.faces]) < 0.05 * MM, axis=1)
    rim = (2 * design.plate_half(board)) ** 2 - (2 * design.recess_half(board)) ** 2
    assert mesh.area_faces[facing & on_plane].sum() > 0.5 * rim, "the front face is mostly missing"
    floor = np.all(np.abs(height[mesh.faces] + design.sheet_thickness) < 0.05 * MM, axis=1)
    assert mesh.area_faces[facing & floor].sum() > 0.5 * (2 * design.recess_half(board)) ** 2, "no recess floor"


def board_frame_solid(mesh: trimesh.Trimesh, board: BoardSpec) -> manifold3d.Manifold:
    return transform(to_manifold(mesh), invert(board.link_T_board))


def check_recess_is_the_board_plus_its_clearance(mesh: trimesh.Trimesh, board: BoardSpec,
                                                 design: MountDesign) -> None:
    """Halfway down the recess its edges lie at the board's half outline plus the clearance
    (measured on each side where the rim is), nothing is inside it, and it has a floor."""
    solid = board_frame_solid(mesh, board)
    section = solid.slice(-design.sheet_thickness / 2)
    expected = board.outline / 2 + design.recess_clearance
    measured = []
    for axis in range(2):
        for sign in (-1, 1):
            lower, upper = [-0.001, -0.001], [0.001, 0.001]  # a 2 mm strip across the centre line...
            lower[axis], upper[axis] = sorted((0.0, sign * (expected + design.rim + 0.001)))  # ...out to one side
            strip = manifold3d.CrossSection.square((upper[0] - lower[0], upper[1] - lower[1])).translate(tuple(lower))
            rim = section ^ strip
            if rim.area() > 0:
                bounds = rim.bounds()  # (x min, y min, x max, y max)
                measured.append(bounds[axis] if sign > 0 else -bounds[axis + 2])
    assert len(measured) >= 3, f"the rim is on only {len(measured)} sides"
    assert np.allclose(measured, expected, atol=0.005 * MM), (np.array(measured) / MM, expected / MM)
    inside = manifold3d.CrossSection.square((2 * expected - 0.0001, 2 * expected - 0.0001), center=True)
    assert (section ^ inside).area() < 1e-8  # under 0.01 mm^2
    floor = solid.slice(-design.sheet_thickness - 0.05 * MM)
    assert (floor ^ inside).area() > 0.5 * inside.area()

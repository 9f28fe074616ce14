"""Object specs (robots/objects/*/object.toml): the shipped puck and cube, the loader's round trip,
each refusal and its message, and boards against the shapes' surfaces worked out by hand."""

import copy
import math

import numpy as np
import pytest

from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.model.objects import (SURFACE_TOLERANCE_M, UnknownObjectError, available_objects, load_object,
                                       load_objects, object_toml, parse_object)
from fidex_graph.model.robots import available_robots, load_robot
from fidex_graph.model.shapes import ShapeSpec
from fidex_graph.model.transforms import invert, transform_points

BOARD = {"rows": 2, "cols": 2, "marker_length": 0.01, "marker_separation": 0.002}  # a 22 mm grid, cut on 27 mm


def board(name="top", ids=(200, 201, 202, 203), xyz=(0, 0, 0.01), rpy=(0, 0, 0), **overrides):
    return {"name": name, **BOARD, "ids": list(ids), "xyz": list(xyz), "rpy": list(rpy), **overrides}


def cylinder_object(*boards, name="thing", dictionary="DICT_6X6_250", radius=0.025, height=0.02, grasp=None):
    """A 50 mm cylinder, 20 mm high, its boards as given (by default one on the top face)."""
    return {"name": name, "dictionary": dictionary, "shape": {"kind": "cylinder", "radius": radius, "height": height},
            "grasp": grasp or {"xyz": [0, 0, 0], "rpy": [0, 0, 0], "width": 2 * radius},
            "boards": list(boards) or [board()]}


def write(folder, data):
    """data as folder/object.toml, written by object_toml."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "object.toml"
    path.write_text(object_toml(parse_object(data, path)))
    return path


@pytest.fixture(scope="module")
def robots():
    return {name: load_robot(name) for name in available_robots()}


def test_shipped_objects_are_the_puck_and_the_cube():
    assert available_objects() == ["cube", "puck"]
    puck, cube = load_object("puck"), load_object("cube")
    assert (puck.shape.kind, puck.shape.radius, puck.shape.height) == ("cylinder", 0.028, 0.025)
    assert [b.name for b in puck.boards] == ["top"] and puck.face_of(puck.boards[0]).name == "+z"
    assert cube.shape.kind == "box" and np.allclose(cube.shape.extents, 0.04)
    assert sorted(cube.face_of(b).name for b in cube.boards) == ["+x", "+y", "+z", "-x", "-y"]  # the bottom bare
    for obj in (puck, cube):
        assert obj.source.parent.name == obj.name
        assert {b.link for b in obj.boards} == {obj.name}


def test_shipped_ids_are_disjoint_from_every_shipped_exoskeleton(robots):
    object_ids = [i for obj in map(load_object, available_objects()) for b in obj.boards for i in b.ids]
    assert len(object_ids) == len(set(object_ids)) == 24
    for robot in robots.values():
        robot_ids = {i for b in robot.spec.boards for i in b.ids}
        assert robot_ids.isdisjoint(object_ids), robot.name
        assert [o.name for o in load_objects("all", robot)] == available_objects()


def test_shipped_markers_are_the_exoskeletons_link_board_markers(robots):
    """No marker smaller than the SO-100's link boards' (14.0625 mm): objects are seen as far as links."""
    smallest_link_marker = min(b.marker_length for b in robots["so100"].spec.boards if b.name != "base")
    for obj in map(load_object, available_objects()):
        for b in obj.boards:
            assert b.marker_length >= smallest_link_marker - 1e-12, (obj.name, b.name)
            assert b.marker_separation / b.marker_length == pytest.approx(0.1)


def test_every_board_corner_lies_on_its_face_and_faces_out():
    """Each marker's corners and the cut square's, in the object frame, on the plane of a face
    (|coordinate| = half the extent along the face's normal) and inside it, the board's z outward."""
    for obj in map(load_object, available_objects()):
        half = obj.shape.extents / 2
        for b in obj.boards:
            points = transform_points(b.link_T_board, np.vstack([b.marker_corners().reshape(-1, 3),
                                                                 b.outline_corners()]))
            normal = b.link_T_board[:3, 2]
            axis = int(np.argmax(np.abs(normal)))
            assert abs(normal[axis]) == pytest.approx(1, abs=1e-7)
            assert np.allclose(points[:, axis], np.sign(normal[axis]) * half[axis], atol=1e-8), (obj.name, b.name)
            others = [k for k in range(3) if k != axis]
            if obj.shape.kind == "cylinder":
                assert np.all(np.hypot(points[:, 0], points[:, 1]) < obj.shape.radius)
            else:
                assert np.all(np.abs(points[:, others]) < half[others])
            if axis != 2:  # side boards read upright: their y is the object's z
                assert np.allclose(b.link_T_board[:3, 1], (0, 0, 1), atol=1e-7), (obj.name, b.name)


def test_round_trip_through_the_writer(tmp_path):
    """Read, write, read: the same object, field by field."""
    for name in available_objects():
        first = load_object(name)
        path = tmp_path / name / "object.toml"
        path.parent.mkdir()
        path.write_text(object_toml(first, header="copied"))
        again = load_object(path.parent)
        assert again.source == path and again.name == first.name
        assert again.shape.kind == first.shape.kind and np.array_equal(again.shape.extents, first.shape.extents)
        assert np.allclose(again.grasp.object_T_grasp, first.grasp.object_T_grasp, atol=1e-9)
        assert again.grasp.width == first.grasp.width
        assert again.fiducials.dictionary_name == first.fiducials.dictionary_name
        for a, b in zip(again.boards, first.boards, strict=True):
            assert (a.name, a.link, a.rows, a.cols, a.ids, a.marker_length, a.marker_separation, a.outline) == \
                (b.name, b.link, b.rows, b.cols, b.ids, b.marker_length, b.marker_separation, b.outline)
            assert np.allclose(a.link_T_board, b.link_T_board, atol=1e-9)


def test_a_box_read_from_its_fields():
    data = {"name": "slab", "dictionary": "DICT_6X6_250", "shape": {"kind": "box", "size": [0.06, 0.04, 0.01]},
            "grasp": {"xyz": [0, 0, 0.005], "rpy": [0, 0, math.pi / 2], "width": 0.04},
            "boards": [board(xyz=(0.015, 0, 0.005))]}
    obj = parse_object(data, "slab.toml")
    assert obj.face_of(obj.boards[0]).name == "+z"
    assert np.allclose(obj.grasp.object_T_grasp[:3, 0], (0, 1, 0))  # the jaws close along object y
    assert np.allclose(obj.grasp.object_T_grasp[:3, 3], (0, 0, 0.005))


def test_a_board_on_the_bottom_face_reads_as_printed():
    """A board on -z with rpy (pi, 0, 0): its z is down, out of the face."""
    obj = parse_object(cylinder_object(board(xyz=(0, 0, -0.01), rpy=(math.pi, 0, 0))), "t.toml")
    assert obj.face_of(obj.boards[0]).name == "-z"


def test_faces_by_hand():
    """A 60 x 40 x 10 mm box: six faces at half the extent along their outward normals, right-handed."""
    shape = ShapeSpec.box((0.06, 0.04, 0.01))
    faces = {face.name: face for face in shape.faces()}
    assert sorted(faces) == ["+x", "+y", "+z", "-x", "-y", "-z"]
    assert np.allclose(faces["+x"].object_T_face[:3, 3], (0.03, 0, 0))
    assert np.allclose(faces["-z"].object_T_face[:3, 3], (0, 0, -0.005))
    assert faces["+x"].half_size == (0.02, 0.005) and faces["+z"].half_size == (0.03, 0.02)
    for face in faces.values():
        assert np.linalg.det(face.object_T_face[:3, :3]) == pytest.approx(1)
        assert face.object_T_face[:3, 2] @ face.object_T_face[:3, 3] > 0  # the normal points out
    assert faces["+z"].overhang(np.array([[0.03, 0.02], [0.0, 0.0]])) == pytest.approx(0)
    assert faces["+z"].overhang(np.array([[0.032, 0.0]])) == pytest.approx(0.002)
    disc = {face.name: face for face in ShapeSpec.cylinder(0.025, 0.02).faces()}
    assert sorted(disc) == ["+z", "-z"]  # the side is curved: no board lies on it
    assert disc["+z"].overhang(np.array([[0.03, 0.04]])) == pytest.approx(0.025)


def override(data, path, value):
    """data with the key at `path` (a tuple of keys and indices) set to value, or removed when value is None."""
    out = copy.deepcopy(data)
    *parents, last = path
    target = out
    for key in parents:
        target = target[key]
    if value is None:
        del target[last]
    else:
        target[last] = value
    return out


BASE = cylinder_object()


@pytest.mark.parametrize("path, value, message", [
    (("name",), "two words", "name 'two words' must be a word"),
    (("name",), None, "name None must be a word"),
    (("dictionary",), "DICT_9X9_1", "dictionary 'DICT_9X9_1' is not an OpenCV predefined dictionary"),
    (("boards",), [], "no [[boards]]"),
    (("boards", 0, "ids"), [200, 201, 202], "board 'top': 2x2 grid needs 4 ids, has 3"),
    (("boards", 0, "ids"), [200, 201, 202, 250], "board 'top': id 250 is outside the dictionary"),
    (("boards", 0, "marker_length"), "big", "board 'top': marker_length must be a length in metres"),
    (("boards", 0, "rpy"), None, "board 'top' lacks rpy"),
    (("shape",), None, "no [shape] table"),
    (("shape", "kind"), "sphere", "shape: kind 'sphere' is not one of cylinder, box"),
    (("shape", "radius"), None, "[shape] lacks radius"),
    (("shape", "radius"), 0.0, "shape: radius must be a length in metres, more than 0"),
    (("shape", "height"), -0.01, "shape: height must be a length in metres, 0..10"),
    (("grasp",), None, "no [grasp] table"),
    (("grasp", "width"), None, "[grasp] lacks width"),
    (("grasp", "width"), 0, "grasp: width must be a length in metres, more than 0"),
    (("grasp", "rpy"), [0, 0], "grasp: xyz and rpy need three numbers each"),
    (("grasp", "xyz"), [0, 0, 0.05], "grasp: xyz [0.0, 0.0, 0.05] lies outside the cylinder"),
    (("boards", 0, "xyz"), [0, 0, 0.0105], "board 'top' lies on no flat face of the cylinder: its cut square is "
                                           "0.5 mm off the plane of the nearest, +z"),
    # the far corners at hypot(12 + 13.5, 13.5) = 28.85 mm from the axis
    (("boards", 0, "xyz"), [0.012, 0, 0.01], "board 'top' hangs 3.9 mm over the edge of face +z of the cylinder"),
    (("boards", 0, "rpy"), [math.pi, 0, 0], "board 'top' lies on face +z printed side in"),
    (("boards", 0, "rpy"), [0, math.pi / 2, 0], "board 'top' lies on no flat face of the cylinder"),
])
def test_each_refusal_says_what_is_wrong(path, value, message):
    with pytest.raises(SpecError) as raised:
        parse_object(override(BASE, path, value), "objects/thing/object.toml")
    text = str(raised.value)
    assert text.startswith("objects/thing/object.toml: ") and "\n" not in text
    assert message in text, text
    if path[0] not in ("name",):
        assert "object 'thing'" in text


def test_a_board_just_inside_the_tolerance_is_accepted():
    """The 27 mm cut square moved along x until its far corners, at hypot(x + 13.5, 13.5) mm from the
    axis, reach the 25 mm rim: half the tolerance over (and off the plane) is accepted, twice refused."""
    x_touching = math.sqrt(0.025**2 - 0.0135**2) - 0.0135
    per_x = (x_touching + 0.0135) / 0.025  # how fast the overhang grows with x
    inside = parse_object(override(BASE, ("boards", 0, "xyz"), [x_touching + SURFACE_TOLERANCE_M / 2 / per_x, 0,
                                                                0.01 + SURFACE_TOLERANCE_M / 2]), "t.toml")
    assert inside.face_of(inside.boards[0]).name == "+z"
    with pytest.raises(SpecError, match="hangs 0.2 mm over"):
        parse_object(override(BASE, ("boards", 0, "xyz"), [x_touching + 2 * SURFACE_TOLERANCE_M / per_x, 0, 0.01]),
                     "t.toml")


def test_overlapping_boards_on_one_object_are_refused():
    data = cylinder_object(board(), board("second", ids=(204, 205, 206, 207), xyz=(0.002, 0, 0.01)))
    with pytest.raises(SpecError, match="boards 'top' and 'second' overlap on link 'thing'"):
        parse_object(data, "t.toml")


def test_ids_shared_with_the_robot_are_refused_naming_object_board_and_ids(tmp_path, robots):
    path = write(tmp_path / "thing", cylinder_object(board(ids=(135, 136, 137, 200))))
    with pytest.raises(SpecError) as raised:
        load_objects([str(path)], robots["so100"])
    assert str(raised.value) == (f"{path}: object 'thing', board 'top': ids 136, 137 are on board 'base' "
                                 f"of robot so100 too")
    load_objects([str(path)], load_robot("so101"))  # so101's boards use 0-89: no clash there


def test_ids_shared_between_objects_are_refused(tmp_path, robots):
    path = write(tmp_path / "thing", cylinder_object(board(ids=(196, 197, 198, 200))))
    with pytest.raises(SpecError) as raised:
        load_objects(["puck", str(path)], robots["so100"])
    assert str(raised.value) == f"{path}: object 'thing', board 'top': id 200 is on board 'top' of object 'puck' too"


def test_an_object_twice_or_in_another_dictionary_is_refused(tmp_path, robots):
    with pytest.raises(SpecError, match="object 'puck' is named twice"):
        load_objects("puck,all", robots["so100"])
    path = write(tmp_path / "other", cylinder_object(dictionary="DICT_4X4_250", name="other"))
    with pytest.raises(SpecError, match="object 'other' uses DICT_4X4_250, robot so100 DICT_6X6_250"):
        load_objects([str(path)], robots["so100"])


def test_names_paths_and_all(tmp_path, robots):
    path = write(tmp_path / "thing", cylinder_object())
    assert [o.name for o in load_objects(f" cube, {path} ", robots["so100"])] == ["cube", "thing"]
    assert [o.name for o in load_objects(["all"], robots["so100"])] == ["cube", "puck"]
    assert load_object(path).source == load_object(path.parent).source == path
    with pytest.raises(UnknownObjectError) as raised:
        load_objects("puck,nope", robots["so100"])
    assert str(raised.value).startswith("unknown object 'nope': give a shipped object's name (cube, puck, or 'all')")


def test_an_unreadable_file_names_itself(tmp_path):
    path = tmp_path / "object.toml"
    path.write_text("name = ")
    with pytest.raises(SpecError, match=f"^{path}: "):
        load_object(path)


def test_face_geometry_against_the_spec_of_a_rotated_board():
    """A board turned 30 degrees about the top face's normal still lies on +z: its corners'
    distance from the face, computed in the face frame, is zero."""
    obj = parse_object(override(BASE, ("boards", 0, "rpy"), [0, 0, math.pi / 6]), "t.toml")
    face = obj.face_of(obj.boards[0])
    corners = transform_points(invert(face.object_T_face) @ obj.boards[0].link_T_board, obj.boards[0].outline_corners())
    assert np.allclose(corners[:, 2], 0, atol=1e-12)
    assert face.overhang(corners[:, :2]) < 0

"""The objects `fidex printables --objects` writes, measured in the files a user gets (STL and 3MF in
mm, object frames) against object.toml: closed solids of the shape's volume less the recesses,
each board's recess at its spec pose as the mounts' are; and the command's refusals."""

import math

import numpy as np
import pytest
import trimesh

from fidex_graph.model.objects import available_objects, load_object
from fidex.printables.mounts import Mount, MountDesign
from fidex.printables.object_solids import CHORD_SAG_M, cylinder_sides, object_filename, sheet_filename
from fidex.printables.solids import box
from fidex.tools import printables_command
from fidex.tools.cli import main
from recess_checks import MM, check_front_face_is_the_board_plane, check_recess_is_the_board_plus_its_clearance

DESIGN = MountDesign()
OBJECTS = available_objects()


@pytest.fixture(scope="module")
def printed(tmp_path_factory):
    """What `fidex printables --objects all --objects-only` writes."""
    folder = tmp_path_factory.mktemp("objects")
    assert main(["printables", "--out", str(folder), "--objects", "all", "--objects-only"]) == 0
    return folder


@pytest.fixture(scope="module")
def solids(printed):
    """object name -> its STL, in metres, in its object frame."""
    out = {}
    for name in OBJECTS:
        mesh = trimesh.load(str(printed / object_filename(load_object(name))), force="mesh")
        mesh.apply_scale(MM)
        out[name] = mesh
    return out


def test_only_the_objects_files_are_written(printed):
    expected = {"objects.3mf"} | {f(load_object(name)) for name in OBJECTS for f in (object_filename, sheet_filename)}
    assert {p.name for p in printed.iterdir()} == expected


def shape_volume(spec) -> float:
    """The printed shape's volume (m^3): a box's, or the inscribed polygon's prism for a cylinder."""
    if spec.shape.kind == "box":
        return float(np.prod(spec.shape.extents))
    sides = cylinder_sides(spec.shape.radius)
    return sides / 2 * spec.shape.radius**2 * math.sin(2 * math.pi / sides) * spec.shape.height


@pytest.mark.parametrize("name", OBJECTS)
def test_solid_is_the_shape_less_one_recess_per_board(name, solids):
    spec = load_object(name)
    mesh = solids[name]
    assert mesh.is_watertight and mesh.is_volume
    recesses = sum((2 * DESIGN.recess_half(b)) ** 2 * DESIGN.sheet_thickness for b in spec.boards)
    assert mesh.volume == pytest.approx(shape_volume(spec) - recesses, rel=1e-6)
    assert np.allclose(mesh.bounds, [-spec.shape.extents / 2, spec.shape.extents / 2], atol=1e-7)


@pytest.mark.parametrize("name", OBJECTS)
def test_each_recess_lies_at_its_boards_spec_pose(name, solids):
    spec = load_object(name)
    for board in spec.boards:
        check_front_face_is_the_board_plane(solids[name], board, DESIGN)
        check_recess_is_the_board_plus_its_clearance(solids[name], board, DESIGN)


def test_the_bare_bottom_is_whole(solids):
    """The face each object stands on carries no recess: its whole area lies at z = -height/2."""
    for name in OBJECTS:
        spec, mesh = load_object(name), solids[name]
        down = (mesh.face_normals[:, 2] < -0.9999) & np.all(
            np.abs(mesh.vertices[mesh.faces][:, :, 2] + spec.shape.height / 2) < 1e-7, axis=1)
        area = shape_volume(spec) / spec.shape.height
        assert mesh.area_faces[down].sum() == pytest.approx(area, rel=1e-6), name


def test_the_cylinder_is_within_the_chord_sag_of_its_circle(solids):
    puck = load_object("puck")
    radii = np.hypot(*solids["puck"].vertices[:, :2].T)
    rim = radii[radii > puck.shape.radius - 1e-3]
    assert np.allclose(rim, puck.shape.radius, atol=1e-9)  # every rim vertex on the circle
    sides = cylinder_sides(puck.shape.radius)
    assert sides % 4 == 0 and puck.shape.radius * (1 - math.cos(math.pi / sides)) <= CHORD_SAG_M


def test_plate_stands_every_object_on_its_bottom(printed, solids):
    scene = trimesh.load(str(printed / "objects.3mf"))
    placed = list(scene.dump())
    assert sorted(scene.geometry) == [f"object_{name}" for name in OBJECTS]
    assert np.allclose(sorted(m.volume for m in placed), sorted(s.volume / MM**3 for s in solids.values()), rtol=1e-6)
    for mesh in placed:
        assert mesh.is_watertight and abs(mesh.bounds[0, 2]) < 1e-6
        up = mesh.face_normals[:, 2] > 0.9999
        assert mesh.area_faces[up].sum() > 500  # the top face, recess and all, faces up (mm^2)
    (a, b) = [m.bounds[:, 0] for m in placed]
    assert a[1] <= b[0] or b[1] <= a[0], "objects overlap on the plate"


@pytest.mark.parametrize("argv, message", [
    (["--objects", "nope"], "unknown object 'nope'"),
    (["--objects", "puck,puck", "--objects-only"], "object 'puck' is named twice"),
    (["--objects-only"], "--objects-only needs --objects NAMES"),
    (["--objects", ","], "--objects ',' names no object"),
])
def test_bad_objects_give_one_line(argv, message, tmp_path, capsys):
    assert main(["printables", "--out", str(tmp_path / "out"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and message in err, err
    assert not (tmp_path / "out").exists()  # refused before anything is made


@pytest.mark.parametrize("text, message", [
    ("name = ", "object.toml: Invalid value"),
    ('name = "thing"\ndictionary = "DICT_6X6_250"\n[shape]\nkind = "cone"\n', "object 'thing': no [[boards]]"),
])
def test_a_bad_object_toml_gives_one_line(text, message, tmp_path, capsys):
    (tmp_path / "thing").mkdir()
    (tmp_path / "thing" / "object.toml").write_text(text)
    assert main(["printables", "--out", str(tmp_path / "out"), "--objects", str(tmp_path / "thing"),
                 "--objects-only"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and message in err, err


def test_an_id_on_the_robot_is_refused_with_the_robot_named(tmp_path, capsys):
    puck = (load_object("puck").source.read_text().replace("ids = [200, 201, 202, 203]", "ids = [200, 201, 202, 73]"))
    (tmp_path / "object.toml").write_text(puck)
    assert main(["printables", "--out", str(tmp_path / "out"), "--objects", str(tmp_path / "object.toml"),
                 "--objects-only"]) == 2
    assert capsys.readouterr().err.strip().endswith("board 'top': id 73 is on board 'shoulder' of robot so100 too")


def test_robot_and_objects_in_one_call(tmp_path, monkeypatch, so100):
    """Without --objects-only the robot's files come as before, beside the objects' (its mounts
    replaced by plates here: test_printables_mounts measures the real ones)."""
    def plate(mounts, robot, board, meshes, design):
        half = design.plate_half(board)
        return Mount(board, design, box((-half, -half, -0.003), (half, half, 0.0)), "-z", 0.0, 0.0)

    monkeypatch.setattr(printables_command, "_mount", plate)
    assert main(["printables", "--out", str(tmp_path), "--objects", "cube", "--no-previews"]) == 0
    names = {p.name for p in tmp_path.iterdir()}
    robot = {"boards.pdf", "charuco.pdf", "mounts.3mf"} | {f"mount_{b.name}.stl" for b in so100.spec.boards}
    assert names == robot | {"objects.3mf", "object_cube.stl", "object_cube_boards.pdf"}

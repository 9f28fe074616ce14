"""fidex design's parts against cases whose answers are known, and the command end to end."""

import numpy as np
import pytest
import trimesh

from fidex_graph.design.candidates import clears_neighbours, fit_to_link, surface_points
from fidex_graph.design.information import Occluders, View, WEAK_PRIOR_SIGMA_RAD, figures, information
from fidex_graph.design.layout import _FixedCandidate, choose
from fidex_graph.design.settings import Candidate, DesignSettings
from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.graph.crlb import corner_crlb
from fidex_graph.model.exoskeleton import load_spec
from fidex_graph.model.meshes import load_link_meshes
from fidex_graph.model.robots import load_bare_robot
from fidex_graph.synthetic.scenes import camera_T_boards, project_corners, sample_scene
from fidex_graph.model.transforms import make_transform
from fidex.tools.cli import main

SETTINGS = DesignSettings()


def test_marker_size_from_pixels_at_the_far_distance():
    # 16 px at 0.8 m with f = 900 px is 14.22 mm, rounded up to 14.3 mm; a 3x3 board is then
    # 3 x 14.3 + 2 x 1.43 mm of markers and gaps plus a 2.5 mm margin each side.
    assert SETTINGS.marker_length == pytest.approx(0.0143)
    marker, separation, outline = SETTINGS.board_shape(3)
    assert (marker, separation) == (pytest.approx(0.0143), pytest.approx(0.00143))
    assert outline == pytest.approx(3 * 0.0143 + 2 * 0.00143 + 0.005)


def test_a_board_is_lifted_onto_the_face_it_looks_out_of():
    box = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    half = SETTINGS.board_shape(3)[2] / 2
    facing_x = make_transform(np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]]), np.zeros(3))  # z along +x
    fitted = fit_to_link(facing_x, half, box, SETTINGS)
    np.testing.assert_allclose(fitted[:3, 3], [0.05 + SETTINGS.standoff_m, 0, 0], atol=1e-9)
    np.testing.assert_allclose(fitted[:3, :3], facing_x[:3, :3])
    beside = facing_x.copy()
    beside[:3, 3] = (0.0, 0.5, 0.0)  # nothing of the box behind the square
    assert fit_to_link(beside, half, box, SETTINGS) is None


def test_a_board_over_a_thin_post_has_too_little_to_sit_on():
    post = trimesh.creation.box(extents=(0.004, 0.004, 0.1))
    assert fit_to_link(np.eye(4), SETTINGS.board_shape(3)[2] / 2, post, SETTINGS) is None


@pytest.fixture(scope="module")
def so100_bare():
    robot = load_bare_robot("so100")
    return robot, load_link_meshes(robot)


def test_the_sweep_catches_a_board_a_neighbour_turns_into(so100_bare, so100):
    robot, meshes = so100_bare
    surfaces = {link: surface_points(mesh, np.random.default_rng(0)) for link, mesh in meshes.items()}
    board = so100.spec.board("upper_arm")  # the published board clears its neighbours
    assert clears_neighbours(Candidate("upper_arm", board.link_T_board, 3, "published"), robot, surfaces,
                                SETTINGS)
    # The same board moved onto the elbow, where the lower arm turns through it.
    elbow = robot.model.joints[robot.model.joint_index("elbow_flex")].parent_T_child_zero[:3, 3]
    at_elbow = board.link_T_board.copy()
    at_elbow[:3, 3] = elbow + 0.5 * (board.link_T_board[:3, 3] - elbow) * np.array([1.0, 0.0, 1.0])
    assert not clears_neighbours(Candidate("upper_arm", at_elbow, 3, "moved"), robot, surfaces, SETTINGS)


def test_the_bound_is_the_cramer_rao_bound_of_the_seen_corners(so100):
    """Without occluders and with the scenes' visibility rules, a layout's per-view bound equals
    fidex_graph.graph.crlb's for the same corners (weak joint prior as the design uses)."""
    settings = DesignSettings(detect_px=0.0, max_view_angle_deg=80.0)
    rng = np.random.default_rng(4)
    scene = sample_scene(so100, rng)
    view = View(scene.angles, scene.base_T_camera)
    layout = figures(information(so100, [view], [_FixedCandidate(b) for b in so100.spec.boards],
                                 Occluders(so100, {}), settings),
                     list(range(len(so100.spec.boards))), 6, settings)
    corners = project_corners(so100, scene)
    observations = []
    for board in so100.spec.boards:
        seen = [k for k, i in enumerate(board.ids) if i in corners]
        if seen:
            observations.append(BoardObservation(board, tuple(board.ids[k] for k in seen),
                                                 board.marker_corners()[seen],
                                                 np.array([corners[board.ids[k]] for k in seen])))
    bound = corner_crlb(so100.model, observations, scene.camera.camera_matrix, scene.angles, scene.base_T_camera,
                        settings.corner_sigma_px, joint_prior_sigmas=np.full(6, WEAK_PRIOR_SIGMA_RAD))
    np.testing.assert_allclose(layout.joint_bound_deg[0], np.degrees(bound.joint_sigmas), rtol=1e-6)
    assert camera_T_boards(so100, scene)  # the scene has boards in view


def test_a_link_hides_what_lies_behind_it(so100):
    meshes = {"base": trimesh.creation.box(extents=(0.02, 0.02, 0.02))}
    view = View(np.zeros(6), make_transform(np.eye(3), np.array([0.0, 0.0, -0.5])))  # looking along +z
    hidden = Occluders(so100, meshes).hidden(view, np.array([[0.0, 0.0, 0.2], [0.0, 0.05, 0.2],
                                                                [0.0, 0.0, -0.2]]))
    assert hidden.tolist() == [True, False, False]


def test_the_choice_finds_the_layout_that_observes_every_joint():
    """Two links, two candidates each, four views: only candidates 1 and 2 together observe both joints."""
    d = 6 + 2 + 1
    info = np.zeros((4, 4, d, d))
    strong = np.eye(d) * 1e8
    one, two = strong.copy(), strong.copy()
    one[7, 7] = 0.0  # candidate 1 sees joint 0 only
    two[6, 6] = 0.0  # candidate 2 sees joint 1 only
    info[:, 1], info[:, 2] = one, two
    info[:, 0] = info[:, 3] = np.eye(d) * 1e2  # weak everywhere
    chosen = choose(info, {"a": [0, 1], "b": [2, 3]}, 2, SETTINGS)
    assert chosen == {"a": 1, "b": 2}
    assert figures(info, [1, 2], 2, SETTINGS).all_observable == 1.0


def test_fidex_design_writes_a_spec_and_compares_it(tmp_path, capsys, so100):
    out = tmp_path / "so100.toml"
    assert main(["design", "--robot", "so100", "--out", str(out), "--views", "20"]) == 0
    printed = capsys.readouterr().out
    spec = load_spec(out, so100.model.links)
    assert sorted(board.link for board in spec.boards) == sorted(so100.model.links)
    assert len({i for board in spec.boards for i in board.ids}) == sum(len(board.ids) for board in spec.boards)
    assert "designed" in printed and "exoskeleton.toml" in printed and "held-out" in printed
    for joint in so100.model.joint_names:
        assert joint in printed
    assert main(["design", "--robot", "so100", "--out", str(out)]) == 2  # no overwriting without --force
    assert "exists" in capsys.readouterr().err
    assert main(["design", "--robot", "no_such_arm", "--out", str(tmp_path / "x.toml")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "unknown robot" in error

"""The exoskeleton spec: the shipped SO-100 layout, board geometry, and validation errors."""

import math

import cv2
import numpy as np
import pytest

from fidex_graph.model.exoskeleton import SpecError, load_spec, parse_spec, squares_intersect
from fidex_graph.model.robots import load_robot

LINK_BOARD = {"rows": 3, "cols": 3, "marker_length": 0.0140625, "marker_separation": 0.00140625}
LINKS = ("base", "arm")

# The published layout (FACTS.md): board -> (link, first id, xyz (m), board z axis in the link frame).
PUBLISHED = {
    "base": ("base", 136, (-0.107, -0.0305, 0.004), (0, 0, 1)),
    "shoulder": ("shoulder", 73, (0.0, 0.01144, 0.077), (0, 1, 0)),
    "upper_arm": ("upper_arm", 82, (-0.03891, 0.0162, -0.012), (-1, 0, 0)),
    "lower_arm": ("lower_arm", 91, (-0.0366, 0.01202, 0.01171), (-1, 0, 0)),
    "wrist": ("wrist", 100, (-0.037, -0.03789, 0.00688), (-1, 0, 0)),
    "gripper": ("gripper", 109, (0.0357, -0.0309, 0.0), (1, 0, 0)),
}


def board_entry(name, link="arm", first_id=0, xyz=(0, 0, 0), rpy=(0, 0, 0), **overrides):
    """A 3x3 link board (45 mm grid) as exoskeleton.toml would give it."""
    entry = {"name": name, "link": link, **LINK_BOARD, "ids": list(range(first_id, first_id + 9)),
             "xyz": list(xyz), "rpy": list(rpy)}
    entry.update(overrides)
    return entry


def spec_dict(*boards, dictionary="DICT_6X6_250"):
    return {"dictionary": dictionary, "boards": list(boards)}


@pytest.fixture(scope="module")
def so100():
    return load_robot("so100")


def test_shipped_spec_has_one_board_per_link(so100):
    spec = so100.spec
    assert spec.dictionary_name == "DICT_6X6_250"
    assert [b.name for b in spec.boards] == ["base", "shoulder", "upper_arm", "lower_arm", "wrist", "gripper", "jaw"]
    assert [b.link for b in spec.boards] == list(so100.model.links)
    assert spec.board("jaw").ids == tuple(range(118, 127))
    assert spec.board("base").ids == tuple(range(136, 172))


def test_shipped_spec_matches_published_layout(so100):
    for name, (link, first_id, xyz, normal) in PUBLISHED.items():
        board = so100.spec.board(name)
        assert board.link == link
        assert board.ids == tuple(range(first_id, first_id + board.rows * board.cols))
        np.testing.assert_allclose(board.link_T_board[:3, 3], xyz, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(board.link_T_board[:3, 2], normal, atol=1e-6, err_msg=name)


def test_shipped_board_sizes(so100):
    """Link boards: 45 mm grid on a 50 mm square; base board: 95 mm grid on 100 mm (FACTS.md)."""
    for board in so100.spec.boards:
        if board.name == "base":
            assert (board.rows, board.cols) == (6, 6)
            assert board.grid_width == pytest.approx(0.095, abs=1e-5)
            assert board.outline == pytest.approx(0.100, abs=1e-5)
        else:
            assert (board.rows, board.cols) == (3, 3)
            assert board.grid_width == pytest.approx(0.045, abs=1e-12)
            assert board.outline == pytest.approx(0.050, abs=1e-12)


def test_load_spec_reads_the_file(so100, tmp_path):
    spec = load_spec(so100.folder / "exoskeleton.toml", so100.model.links)
    assert [b.ids for b in spec.boards] == [b.ids for b in so100.spec.boards]
    broken = tmp_path / "exoskeleton.toml"
    broken.write_text("dictionary = ")
    with pytest.raises(SpecError, match="exoskeleton.toml"):
        load_spec(broken, so100.model.links)


def test_dictionary_and_marker_lookup(so100):
    spec = so100.spec
    assert spec.dictionary.bytesList.shape[0] == 250
    lookup = spec.marker_lookup()
    assert len(lookup) == sum(len(b.ids) for b in spec.boards)
    shoulder = [b.name for b in spec.boards].index("shoulder")
    assert lookup[73] == (shoulder, 0)
    assert lookup[77] == (shoulder, 4)
    assert lookup[171] == (0, 35)


def test_link_board_corners_by_hand():
    """45 mm grid: markers 14.0625 mm, pitch 15.46875 mm, TL marker at (-x, +y), row-major ids."""
    board = parse_spec(spec_dict(board_entry("b")), LINKS).boards[0]
    corners_mm = board.marker_corners() * 1000
    assert corners_mm.shape == (9, 4, 3)
    np.testing.assert_allclose(corners_mm[0], [(-22.5, 22.5, 0), (-8.4375, 22.5, 0), (-8.4375, 8.4375, 0),
                                               (-22.5, 8.4375, 0)], atol=1e-9)
    np.testing.assert_allclose(corners_mm[4], [(-7.03125, 7.03125, 0), (7.03125, 7.03125, 0),
                                               (7.03125, -7.03125, 0), (-7.03125, -7.03125, 0)], atol=1e-9)
    np.testing.assert_allclose(corners_mm[2, 0], (8.4375, 22.5, 0), atol=1e-9)  # end of the top row
    np.testing.assert_allclose(corners_mm[6, 0], (-22.5, -8.4375, 0), atol=1e-9)  # start of the bottom row
    np.testing.assert_allclose(corners_mm[8, 2], (22.5, -22.5, 0), atol=1e-9)
    np.testing.assert_allclose(board.outline_corners() * 1000, [(-25, 25, 0), (25, 25, 0), (25, -25, 0), (-25, -25, 0)],
                               atol=1e-9)


def test_corners_match_opencv_grid_board(so100):
    """OpenCV's GridBoard puts the top-left corner at its origin with y down, z into the face."""
    for board in so100.spec.boards:
        grid = cv2.aruco.GridBoard((board.cols, board.rows), board.marker_length, board.marker_separation,
                                   so100.spec.dictionary, np.array(board.ids))
        opencv = np.array(grid.getObjPoints())
        ours = np.stack([opencv[..., 0] - board.grid_width / 2, board.grid_height / 2 - opencv[..., 1],
                         -opencv[..., 2]], axis=-1)
        np.testing.assert_allclose(board.marker_corners(), ours, rtol=0, atol=1e-8, err_msg=board.name)  # float32
        assert list(grid.getIds().ravel()) == list(board.ids)


def test_corners_match_a_printed_and_detected_board():
    """Print a board (10 px per mm), detect it: ids and corner order land where the spec says."""
    board = parse_spec(spec_dict(board_entry("b", first_id=40, marker_length=0.02, marker_separation=0.005)),
                       LINKS).boards[0]
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_6X6_250)
    grid = cv2.aruco.GridBoard((3, 3), board.marker_length, board.marker_separation, dictionary, np.array(board.ids))
    margin_px, px_per_m = 50, 10_000.0
    side_px = round(board.grid_width * px_per_m) + 2 * margin_px
    image = grid.generateImage((side_px, side_px), marginSize=margin_px)
    corners, ids, _ = cv2.aruco.ArucoDetector(dictionary, cv2.aruco.DetectorParameters()).detectMarkers(image)
    assert sorted(ids.ravel()) == list(board.ids)
    centre_px = (side_px - 1) / 2  # pixel centres sit at integer coordinates
    expected = board.marker_corners()
    for marker_id, image_corners in zip(ids.ravel(), corners):
        u, v = image_corners[0, :, 0], image_corners[0, :, 1]
        board_xy = np.stack([(u - centre_px) / px_per_m, (centre_px - v) / px_per_m], axis=1)
        np.testing.assert_allclose(board_xy, expected[board.ids.index(marker_id), :, :2], atol=1.5e-4)


def test_outline_key_and_default():
    spec = parse_spec(spec_dict(board_entry("a"), board_entry("b", first_id=9, xyz=(0.2, 0, 0), outline=0.06)), LINKS)
    assert spec.board("a").outline == pytest.approx(0.045 + 0.005)
    assert spec.board("b").outline == 0.06
    with pytest.raises(SpecError, match="'small'.*smaller than its marker grid"):
        parse_spec(spec_dict(board_entry("small", outline=0.04)), LINKS)


@pytest.mark.parametrize("boards, message", [
    ([board_entry("stray", link="tail")], "board 'stray' is on unknown link 'tail'"),
    ([board_entry("first"), board_entry("second", link="base", first_id=8)],
     "id 8 is on both board 'first' and board 'second'"),
    ([board_entry("edge", first_id=242)], "board 'edge': id 250 is outside the dictionary"),
    ([board_entry("negative", first_id=-1)], "board 'negative': id -1 is outside the dictionary"),
    ([board_entry("short", ids=list(range(8)))], "board 'short': 3x3 grid needs 9 ids, has 8"),
    ([board_entry("bare", rpy=[0, 0])], "board 'bare': xyz and rpy need three numbers"),
    ([board_entry("empty", rows=0, ids=[])], "board 'empty': rows and cols must be positive"),
    ([board_entry("dot", marker_length=0.0)], "board 'dot': marker_length must be > 0"),
    ([board_entry("wordy", outline="big")], "board 'wordy': outline must be a length in metres"),
    ([{k: v for k, v in board_entry("partial").items() if k != "ids"}], "board 'partial' lacks ids"),
    ([board_entry("twin"), board_entry("twin", link="base", first_id=9)], "two boards are named 'twin'"),
    ([board_entry("flat"), board_entry("shifted", first_id=9, xyz=(0.03, 0.01, 0))],
     "boards 'flat' and 'shifted' overlap on link 'arm'"),
    ([board_entry("flat"), board_entry("crossing", first_id=9, xyz=(0.01, 0, 0.005), rpy=(0, math.pi / 2, 0))],
     "boards 'flat' and 'crossing' overlap on link 'arm'"),
    ([board_entry("flat"), board_entry("leaning", first_id=9, xyz=(0, 0.03, 0.01), rpy=(math.pi / 4, 0, 0))],
     "boards 'flat' and 'leaning' overlap on link 'arm'"),
])
def test_validation_errors_name_the_board(boards, message):
    with pytest.raises(SpecError) as raised:
        parse_spec(spec_dict(*boards), LINKS, source="arm.toml")
    assert str(raised.value).startswith("arm.toml: ")
    assert message in str(raised.value)


@pytest.mark.parametrize("dictionary", ["DICT_6X6_9999", "ARUCO_6X6_250", "CORNER_REFINE_SUBPIX", 250, None])
def test_bad_dictionary_name(dictionary):
    with pytest.raises(SpecError, match="not an OpenCV predefined dictionary"):
        parse_spec(spec_dict(board_entry("b"), dictionary=dictionary), LINKS)


def test_no_boards():
    with pytest.raises(SpecError, match="no \\[\\[boards\\]\\]"):
        parse_spec({"dictionary": "DICT_6X6_250"}, LINKS)


def test_separate_boards_on_one_link_are_accepted():
    spec = parse_spec(spec_dict(
        board_entry("front"),
        board_entry("beside", first_id=9, xyz=(0.052, 0, 0)),  # coplanar, 2 mm gap
        board_entry("side", first_id=18, xyz=(-0.03, 0, 0.03), rpy=(0, math.pi / 2, 0)),  # at right angles, apart
        board_entry("other_link", link="base", first_id=27),  # the same pose on another link is fine
    ), LINKS)
    assert [b.name for b in spec.boards] == ["front", "beside", "side", "other_link"]
    assert spec.board("beside").link_T_board[0, 3] == 0.052


def square(xyz=(0.0, 0.0, 0.0), rotation=np.eye(3), side=0.05):
    """A square's corners (4, 3): side (m) in its own x-y plane, rotated then moved to xyz (m)."""
    h = side / 2
    return np.array([(-h, h, 0), (h, h, 0), (h, -h, 0), (-h, -h, 0)]) @ np.asarray(rotation).T + xyz


def rotation_about(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k


QUARTER_Y = rotation_about((0, 1, 0), math.pi / 2)


@pytest.mark.parametrize("b, meets", [
    (square(), True),
    (square((0.03, 0.01, 0)), True),  # coplanar, overlapping
    (square((0.02, 0, 0), side=0.005), True),  # coplanar, inside
    (square(side=0.08), True),  # coplanar, containing
    (square((0.05, 0, 0)), True),  # coplanar, sharing an edge
    (square((0.05005, 0, 0)), True),  # coplanar, within the 0.1 mm tolerance
    (square((0.051, 0, 0)), False),  # coplanar, 1 mm apart
    (square(rotation=rotation_about((0, 0, 1), math.pi / 4)), True),  # coplanar star: no corner inside the other
    (square((0, 0, 0.01)), False),  # parallel, 10 mm above
    (square(rotation=QUARTER_Y), True),  # a cross through both centres
    (square((0, 0, 0.025), QUARTER_Y), True),  # a T: one edge resting on the other's face
    (square((0, 0, 0.026), QUARTER_Y), False),  # the T lifted 1 mm
    (square((0.04, 0, 0), QUARTER_Y), False),  # at right angles, its plane missing the other
    (square((0, 0, 0), rotation_about((1, 0, 0), 0.7), side=0.01), True),  # small, tilted through the middle
    (square((0, 0, 0), rotation_about((1, 1, 0), 0.3), side=0.2), True),  # large, tilted, around the other
    (square((0, 0.06, 0.02), rotation_about((1, 0, 0), 0.7)), False),  # tilted, beside
])
def test_squares_intersect_hand_made(b, meets):
    a = square()
    assert squares_intersect(a, b) is meets
    assert squares_intersect(b, a) is meets


def test_squares_intersect_nearly_coplanar():
    """Coplanar squares tilted by 0.01-3 mrad keep their answer; truth from dense sampling."""
    rng = np.random.default_rng(11)
    a = square()
    grid = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 41), np.linspace(-0.5, 0.5, 41)), -1).reshape(-1, 2)
    checked = {True: 0, False: 0}
    while min(checked.values()) < 40:
        offset, turn = rng.uniform(-0.06, 0.06, 2), rng.uniform(0, math.pi / 2)
        in_plane = rotation_about((0, 0, 1), turn)

        def b_overlaps_a(side):
            points = np.c_[grid * side, np.zeros(len(grid))] @ in_plane.T
            return bool(np.any(np.all(np.abs(points[:, :2] + offset) <= 0.025, axis=1)))

        if b_overlaps_a(0.046) != b_overlaps_a(0.054):
            continue  # within 2 mm of touching: leave to the hand-made cases
        tilt = rotation_about((*rng.normal(size=2), 0), 10 ** rng.uniform(-5, -2.5))
        b = square((*offset, 0), tilt @ in_plane)
        truth = b_overlaps_a(0.05)
        assert squares_intersect(a, b) is truth, (offset, turn)
        checked[truth] += 1

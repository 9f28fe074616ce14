"""The printed sheets, measured as a printer would print them: each PDF rasterised by poppler
(pdftoppm) at 600 dpi, every marker found by fidex's own detector, every length measured in
pixels against the spec."""

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from fidex_graph.model.exoskeleton import ExoskeletonSpec
from fidex_graph.model.objects import load_object
from fidex_graph.vision.charuco import DEFAULT_CHARUCO, CharucoSpec, CharucoSpecError, parse_charuco_spec
from fidex_graph.vision.detection import detect_markers, make_detector
from fidex.printables.sheets import PAPERS, write_board_sheets, write_charuco_sheet

DPI = 600
PX_PER_M = DPI / 0.0254
SCALE_TOLERANCE = 1e-3  # 0.1 %

if shutil.which("pdftoppm") is None:
    pytest.fail("pdftoppm is missing: apt-get install poppler-utils", pytrace=False)


def rasterise(pdf, dpi=DPI) -> list[np.ndarray]:
    """The PDF's pages as grey images, one pixel per 1/dpi inch."""
    prefix = pdf.with_suffix("")
    subprocess.run(["pdftoppm", "-r", str(dpi), "-gray", str(pdf), str(prefix)], check=True)
    pages = sorted(pdf.parent.glob(f"{prefix.name}-*.pgm"))
    return [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in pages]


def pdf_text(pdf) -> str:
    return subprocess.run(["pdftotext", "-layout", str(pdf), "-"], check=True, capture_output=True, text=True).stdout


@dataclass(frozen=True)
class Sheet:
    spec: ExoskeletonSpec  # the boards printed
    carrier: str  # what the labels call a board's link: "link", or "object"
    paper: str
    pdf: Path
    pages: list[np.ndarray]  # rasterised at DPI
    placements: list


# The SO-100's boards on both papers, and each shipped object's (cube: every face's board) on one.
SHEETS = [("so100", paper) for paper in sorted(PAPERS)] + [("puck", "a4"), ("cube", "letter")]


@pytest.fixture(scope="module", params=SHEETS, ids=[f"{owner}-{paper}" for owner, paper in SHEETS])
def board_pages(request, so100, tmp_path_factory):
    owner, paper = request.param
    spec, carrier = (so100.spec, "link") if owner == "so100" else (load_object(owner).fiducials, "object")
    pdf = tmp_path_factory.mktemp(f"sheets_{owner}_{paper}") / "boards.pdf"
    notes = {board.name: [f"note for {board.name}"] for board in spec.boards}
    placements = write_board_sheets(pdf, spec, f"fidex boards — {owner}", paper, notes, carrier=carrier)
    return Sheet(spec, carrier, paper, pdf, rasterise(pdf), placements)


def test_every_spec_id_is_printed_once_and_no_other(board_pages):
    sheet = board_pages
    found = [m.marker_id for page in sheet.pages for m in detect_markers(make_detector(sheet.spec), page)]
    expected = [i for board in sheet.spec.boards for i in board.ids]
    assert sorted(found) == sorted(expected), sheet.paper
    assert len(sheet.pages) == max(p.page for p in sheet.placements) + 1


def test_markers_are_the_spec_size(board_pages):
    """Each marker's black border, measured across its top row of modules and down its left column
    as the ink poppler lays there (anti-aliased edges count by their darkness), is marker_length
    long within 0.1 %. (The detector's corners sit up to a pixel inside the ink: the pitch is
    measured from them, a marker's size from the ink.)"""
    sheet = board_pages
    lookup = sheet.spec.marker_lookup()
    measured = set()
    for page in sheet.pages:
        darkness = 1.0 - page.astype(float) / 255.0
        for marker in detect_markers(make_detector(sheet.spec), page):
            board = sheet.spec.boards[lookup[marker.marker_id][0]]
            side_px = board.marker_length * PX_PER_M
            module_px = side_px / (sheet.spec.dictionary.markerSize + 2)
            reach = int(0.4 * board.marker_separation * PX_PER_M)  # into the gap, short of any neighbour
            top_left = marker.corners[0]
            row = int(round(top_left[1] + module_px / 2))  # through the top border's modules
            col = int(round(top_left[0] + module_px / 2))  # down the left border's
            x0, y0 = int(top_left[0]) - reach, int(top_left[1]) - reach
            width = darkness[row, x0:x0 + int(side_px) + 2 * reach].sum()
            height = darkness[y0:y0 + int(side_px) + 2 * reach, col].sum()
            assert abs(width / side_px - 1) < SCALE_TOLERANCE and abs(height / side_px - 1) < SCALE_TOLERANCE, \
                (board.name, marker.marker_id, width / side_px, height / side_px)
            measured.add(board.name)
    assert measured == {board.name for board in sheet.spec.boards}


def test_markers_are_spaced_at_the_spec_pitch(board_pages):
    """The marker centres of each board, fitted to its grid (row r, column c at (c, r) pitches,
    x right and y down as printed) by a least-squares similarity, lie one spec pitch apart
    within 0.1 %, in the right order (no turn or mirror), each within 1 px of its place.

    One pair alone is off by up to 0.16 %: poppler snaps each marker's edges to the 42 um
    pixel grid; the fit over a board averages that out. A 2x2 board (the objects') has only
    one pitch to fit over: there the bound is the snap itself, half a pixel at either centre,
    1 px in 365 (0.27 %); test_markers_are_the_spec_size holds its markers to 0.1 %.
    """
    spec, paper = board_pages.spec, board_pages.paper
    detector = make_detector(spec)
    lookup = spec.marker_lookup()
    measured = set()
    for page in board_pages.pages:
        centres = {m.marker_id: m.corners.mean(axis=0) for m in detect_markers(detector, page)}
        for index in {lookup[i][0] for i in centres}:
            board = spec.boards[index]
            grid = np.array([divmod(k, board.cols)[::-1] for k in range(len(board.ids))], float)  # (col, row)
            seen = np.array([centres[i] for i in board.ids])
            g, s = grid - grid.mean(axis=0), seen - seen.mean(axis=0)
            scale = np.sum(g * s) / np.sum(g * g)  # px per pitch, if the fit has no turn
            turn = np.sum(g[:, 0] * s[:, 1] - g[:, 1] * s[:, 0]) / np.sum(g * g)
            residual = np.linalg.norm(s - scale * g - turn * np.stack([-g[:, 1], g[:, 0]], axis=1), axis=1)
            one_pitch = min(board.rows, board.cols) == 2
            tolerance = 1.0 / (board.pitch * PX_PER_M) if one_pitch else SCALE_TOLERANCE
            assert abs(scale / (board.pitch * PX_PER_M) - 1) < tolerance, (paper, board.name, scale)
            assert abs(turn) < 1e-3 * scale and residual.max() < 1.0, (paper, board.name, turn, residual.max())
            measured.add(board.name)
    assert measured == {board.name for board in spec.boards}


def test_each_page_has_a_true_100_mm_ruler(board_pages):
    """The ruler's 0 and 100 mm ticks lie 100 mm apart at 600 dpi, within 0.1 %."""
    for page in board_pages.pages:
        assert abs(measure_ruler_mm(page) - 100.0) < 0.1


def measure_ruler_mm(page: np.ndarray) -> float:
    """Distance (mm) between the first and last long (10 mm) tick of the ruler at the page's bottom."""
    ink = page < 128
    base = np.flatnonzero(ink.sum(axis=1) > 0.9 * 0.1 * PX_PER_M).max()  # the ruler's long horizontal stroke
    extent = np.flatnonzero(ink[base])
    band = ink[base - int(0.0035 * PX_PER_M):base - int(0.0026 * PX_PER_M), extent[0]:extent[-1] + 1]
    columns = np.flatnonzero(band.any(axis=0))  # only the 4 mm ticks reach this high
    ticks = np.split(columns, np.flatnonzero(np.diff(columns) > 1) + 1)
    assert len(ticks) == 11, f"found {len(ticks)} long ticks"
    return (ticks[-1].mean() - ticks[0].mean()) / PX_PER_M * 1e3


def test_labels_say_what_each_board_is(board_pages):
    text = " ".join(pdf_text(board_pages.pdf).split())
    assert "PRINT AT 100 %" in text
    for board in board_pages.spec.boards:
        assert f"{board.name} · {board_pages.carrier} {board.link} · ids {board.ids[0]}–{board.ids[-1]}" in text
        assert f"note for {board.name}" in text
        assert f"cut {board.outline * 1e3:.1f} mm square" in text


@pytest.mark.parametrize("paper", sorted(PAPERS))
def test_charuco_sheet_measures_true(paper, tmp_path):
    """Every ChArUco corner found with its id, adjacent corners one square apart within 0.1 %."""
    pdf = tmp_path / "charuco.pdf"
    write_charuco_sheet(pdf, DEFAULT_CHARUCO, paper)
    (page,) = rasterise(pdf)
    detector = cv2.aruco.CharucoDetector(DEFAULT_CHARUCO.board())
    corners, ids, _, _ = detector.detectBoard(page)
    inner = (DEFAULT_CHARUCO.squares_x - 1) * (DEFAULT_CHARUCO.squares_y - 1)
    assert ids is not None and sorted(ids.ravel()) == list(range(inner))
    by_id = dict(zip(ids.ravel(), corners.reshape(-1, 2)))
    across = DEFAULT_CHARUCO.squares_x - 1
    square_px = DEFAULT_CHARUCO.square_length * PX_PER_M
    ratios = [np.linalg.norm(by_id[k + step] - by_id[k]) / square_px
              for k in by_id for step in (1, across) if k + step in by_id and (step != 1 or (k + 1) % across)]
    assert len(ratios) == 2 * inner - across - (DEFAULT_CHARUCO.squares_y - 1)
    assert np.all(np.abs(np.array(ratios) - 1) < SCALE_TOLERANCE)
    assert "PRINT AT 100 %" in pdf_text(pdf)
    assert abs(measure_ruler_mm(page) - 100.0) < 0.1


def test_charuco_layout_is_opencvs():
    """The sheet draws markers in the squares OpenCV's board puts them, black squares in the others."""
    spec = DEFAULT_CHARUCO
    image = spec.board().generateImage((spec.squares_x * 40, spec.squares_y * 40), marginSize=0, borderBits=1)
    for col, row in spec.black_squares():
        assert image[row * 40 + 2, col * 40 + 2] == 0
    for _, col, row in spec.marker_squares():
        assert image[row * 40 + 2, col * 40 + 2] == 255  # the white margin around the marker
    assert len(spec.black_squares()) + len(spec.marker_squares()) == spec.squares_x * spec.squares_y


def test_charuco_parameters_parse_and_refuse():
    spec = parse_charuco_spec("squares=7x5, square_mm=30,marker_mm=22,dictionary=dict_4x4_50,legacy=1")
    assert spec == CharucoSpec(7, 5, 0.030, 0.022, "DICT_4X4_50", True)
    assert parse_charuco_spec("") == DEFAULT_CHARUCO
    for bad, message in (("squares=7", "squares takes COLSxROWS"), ("size=3", "KEY one of"),
                         ("marker_mm=25", "smaller than its square"), ("dictionary=DICT_9X9", "not an OpenCV"),
                         ("squares=30x30", "need 450 markers"), ("legacy=yes", "legacy takes 0|1")):
        with pytest.raises(CharucoSpecError, match=message):
            parse_charuco_spec(bad)


def test_a_board_too_big_for_the_paper_is_refused(tmp_path):
    with pytest.raises(ValueError, match="does not fit on a4"):
        write_charuco_sheet(tmp_path / "c.pdf", CharucoSpec(12, 16, 0.02, 0.015, "DICT_5X5_100"), "a4")

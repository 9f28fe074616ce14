"""Printable PDF sheets at exact scale: the exoskeleton's and objects' boards, and the ChArUco calibration board.

Every marker is drawn as vector rectangles, one filled path per marker, never as an embedded
image: rasterised at 600 dpi by poppler a vector 45 mm grid measured 44.995 mm (-0.010 %)
while an embedded image of it printed 0.08-0.2 % large (poppler snaps image edges outward).
Each page says "print at 100 %" and carries a 100 mm ruler to check the printer against.

Page coordinates are PDF points (1/72 inch), origin at the bottom-left, y up; lengths come in
metres from the specs and are converted here, at the edge.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from reportlab.lib.pagesizes import A4, LETTER
from reportlab.pdfbase.pdfmetrics import stringWidth
from reportlab.pdfgen.canvas import Canvas

from fidex_graph.vision.charuco import CharucoSpec
from fidex_graph.model.exoskeleton import BoardSpec, ExoskeletonSpec

PAPERS = {"a4": A4, "letter": LETTER}  # (width, height) in points, portrait
POINTS_PER_M = 72 / 0.0254
MARGIN_M = 0.010  # paper edge to anything drawn; most printers cannot print closer than ~5 mm
CUT_MARK_GAP_M = 0.001  # cut marks start this far outside the cut square's corner...
CUT_MARK_LENGTH_M = 0.0035  # ...and run this long along each edge's line
CELL_PAD_M = 0.002  # space between neighbouring boards' cut marks and labels
FONT, BOLD = "Helvetica", "Helvetica-Bold"
LABEL_PT = 7.0
LINE_M = 0.0034  # one label line
LABEL_WIDTH_M = 0.058  # labels wrap at this width, or at the board's if it is wider
RULER_LENGTH_M = 0.100
HEADER_M = 0.014  # title lines at the top of a page
FOOTER_M = 0.016  # the ruler at the bottom


def _pt(length_m: float) -> float:
    return length_m * POINTS_PER_M


def paper_size(paper: str) -> tuple[float, float]:
    """(width, height) of a paper name in points."""
    try:
        return PAPERS[paper.lower()]
    except KeyError:
        raise ValueError(f"unknown paper {paper!r} (choose from {', '.join(PAPERS)})") from None


# ---------------------------------------------------------------- drawing primitives


def marker_modules(dictionary: cv2.aruco.Dictionary, marker_id: int) -> np.ndarray:
    """The marker's modules, its one-module black border included: (n, n) bool, True = ink, row 0 printed on top."""
    modules = dictionary.markerSize + 2
    return cv2.aruco.generateImageMarker(dictionary, marker_id, modules, borderBits=1) < 128


def draw_marker(canvas: Canvas, modules: np.ndarray, left_pt: float, top_pt: float, side_pt: float) -> None:
    """Fill the ink modules of a marker whose top-left corner is at (left, top) as one path.

    Each row's runs of ink become one rectangle; one path for the whole marker leaves no
    hairline seams between neighbouring rectangles when rasterised.
    """
    cell = side_pt / modules.shape[0]
    path = canvas.beginPath()
    for row, ink in enumerate(modules):
        edges = np.flatnonzero(np.diff(np.concatenate([[0], ink.astype(np.int8), [0]])))
        for start, stop in zip(edges[::2], edges[1::2]):
            path.rect(left_pt + start * cell, top_pt - (row + 1) * cell, (stop - start) * cell, cell)
    canvas.drawPath(path, stroke=0, fill=1)


def draw_cut_marks(canvas: Canvas, centre_pt: tuple[float, float], side_m: float) -> None:
    """Short lines on the extension of each edge of a square, outside its corners, to cut along."""
    cx, cy = centre_pt
    half, gap, length = _pt(side_m / 2), _pt(CUT_MARK_GAP_M), _pt(CUT_MARK_LENGTH_M)
    canvas.setLineWidth(0.3)
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = cx + sx * half, cy + sy * half
            canvas.line(x + sx * gap, y, x + sx * (gap + length), y)
            canvas.line(x, y + sy * gap, x, y + sy * (gap + length))


def draw_ruler(canvas: Canvas, left_pt: float, bottom_pt: float) -> None:
    """A 100 mm ruler: ticks every millimetre, longer every 5 and 10, labelled in centimetres."""
    canvas.setLineWidth(0.3)
    canvas.line(left_pt, bottom_pt, left_pt + _pt(RULER_LENGTH_M), bottom_pt)
    canvas.setFont(FONT, 6)
    for mm in range(0, 101):
        x = left_pt + _pt(mm / 1e3)
        tick = 4.0 if mm % 10 == 0 else 2.5 if mm % 5 == 0 else 1.5
        canvas.line(x, bottom_pt, x, bottom_pt + _pt(tick / 1e3))
        if mm % 10 == 0:
            canvas.drawCentredString(x, bottom_pt + _pt(0.0055), str(mm))
    canvas.drawString(left_pt + _pt(RULER_LENGTH_M + 0.003), bottom_pt + _pt(0.001),
                      "100 mm: measure it; if it is not 100 mm, print again at 100 % (actual size)")


def _header(canvas: Canvas, page_size: tuple[float, float], title: str, text: str) -> None:
    """A bold title line and the text wrapped under it, at the top of the page."""
    width, height = page_size
    y = height - _pt(MARGIN_M) - 9
    canvas.setFont(BOLD, 9)
    canvas.drawString(_pt(MARGIN_M), y, title)
    canvas.setFont(FONT, 7)
    for line in _wrap(text, FONT, 7, width - 2 * _pt(MARGIN_M)):
        y -= 9
        canvas.drawString(_pt(MARGIN_M), y, line)


def _wrap(text: str, font: str, size: float, width_pt: float) -> list[str]:
    lines, line = [], ""
    for word in text.split():
        candidate = f"{line} {word}".strip()
        if line and stringWidth(candidate, font, size) > width_pt:
            lines.append(line)
            line = word
        else:
            line = candidate
    return lines + ([line] if line else [])


# ---------------------------------------------------------------- exoskeleton boards


@dataclass(frozen=True)
class BoardPlacement:
    board: BoardSpec
    page: int  # from 0
    centre_pt: tuple[float, float]  # the board frame's origin on the page


def _id_range(ids: tuple[int, ...]) -> str:
    consecutive = all(b == a + 1 for a, b in zip(ids, ids[1:]))
    return f"{ids[0]}–{ids[-1]}" if consecutive and len(ids) > 1 else ", ".join(map(str, ids))


def board_label(board: BoardSpec, carrier: str = "link") -> list[str]:
    """What is printed under a board besides its note: name, what it is on (`carrier` names what
    its `link` is: a robot's link, or an object), ids, sizes."""
    return [f"{board.name}  ·  {carrier} {board.link}  ·  ids {_id_range(board.ids)}",
            f"{board.rows}×{board.cols} markers of {board.marker_length * 1e3:.2f} mm, gaps "
            f"{board.marker_separation * 1e3:.2f} mm; cut {board.outline * 1e3:.1f} mm square"]


def _cell_size(board: BoardSpec, label_lines: int) -> tuple[float, float]:
    """Width and height (m) a board takes on the page with its cut marks and label."""
    side = board.outline + 2 * (CUT_MARK_GAP_M + CUT_MARK_LENGTH_M)
    return max(side, LABEL_WIDTH_M) + CELL_PAD_M, side + label_lines * LINE_M + CELL_PAD_M


def layout_boards(boards: tuple[BoardSpec, ...], page_size: tuple[float, float],
                  label_lines: dict[str, int]) -> list[BoardPlacement]:
    """Shelf packing, tallest boards first, over as many pages as needed."""
    width = page_size[0] / POINTS_PER_M - 2 * MARGIN_M
    height = page_size[1] / POINTS_PER_M - 2 * MARGIN_M - HEADER_M - FOOTER_M
    order = sorted(boards, key=lambda b: -_cell_size(b, label_lines[b.name])[1])
    placements, page, x, shelf_top, shelf_height = [], 0, 0.0, 0.0, 0.0
    for board in order:
        cell_w, cell_h = _cell_size(board, label_lines[board.name])
        if cell_w > width or cell_h > height:
            raise ValueError(f"board {board.name!r} ({board.outline * 1e3:.0f} mm) does not fit on this paper")
        if x + cell_w > width:  # next shelf
            x, shelf_top, shelf_height = 0.0, shelf_top + shelf_height, 0.0
        if shelf_top + cell_h > height:  # next page
            page, x, shelf_top, shelf_height = page + 1, 0.0, 0.0, 0.0
        side = board.outline + 2 * (CUT_MARK_GAP_M + CUT_MARK_LENGTH_M)
        centre_x = MARGIN_M + x + (cell_w - CELL_PAD_M) / 2
        centre_y = page_size[1] / POINTS_PER_M - MARGIN_M - HEADER_M - shelf_top - side / 2
        placements.append(BoardPlacement(board, page, (_pt(centre_x), _pt(centre_y))))
        x += cell_w
        shelf_height = max(shelf_height, cell_h)
    return placements


def draw_board(canvas: Canvas, board: BoardSpec, dictionary: cv2.aruco.Dictionary,
               centre_pt: tuple[float, float]) -> None:
    """The board's markers at 1:1 with its centre (board frame origin) at `centre_pt`, and its cut marks."""
    canvas.setFillColorRGB(0, 0, 0)
    canvas.setStrokeColorRGB(0, 0, 0)
    cx, cy = centre_pt
    for marker_id, corners in zip(board.ids, board.marker_corners()):
        draw_marker(canvas, marker_modules(dictionary, marker_id), cx + _pt(corners[0, 0]), cy + _pt(corners[0, 1]),
                    _pt(board.marker_length))
    draw_cut_marks(canvas, centre_pt, board.outline)


def write_board_sheets(path: Path, spec: ExoskeletonSpec, title: str, paper: str, notes: dict[str, list[str]],
                       carrier: str = "link") -> list[BoardPlacement]:
    """Every board of the spec, labelled, with `notes[board name]` (e.g. where its mount goes) under it;
    `title` heads every page ("fidex exoskeleton boards — robot so100"), `carrier` as board_label's."""
    page_size = paper_size(paper)
    texts = {board.name: [line for text in board_label(board, carrier) + notes.get(board.name, [])
                          for line in _wrap(text, FONT, LABEL_PT, _pt(max(board.outline, LABEL_WIDTH_M)))]
             for board in spec.boards}
    placements = layout_boards(spec.boards, page_size, {name: len(lines) for name, lines in texts.items()})
    pages = max(p.page for p in placements) + 1
    canvas = Canvas(str(path), pagesize=page_size, pageCompression=1)
    canvas.setTitle(title)
    for page in range(pages):
        _header(canvas, page_size, f"{title} — page {page + 1} of {pages}",
                f"PRINT AT 100 % (actual size, no 'fit to page'). Dictionary {spec.dictionary_name}; marker ids run "
                f"row by row from the top-left. Cut each board on its marks and lay it in its recess, "
                f"printed face up.")
        for placement in (p for p in placements if p.page == page):
            board = placement.board
            draw_board(canvas, board, spec.dictionary, placement.centre_pt)
            cx, cy = placement.centre_pt
            y = cy - _pt(board.outline / 2 + CUT_MARK_GAP_M + CUT_MARK_LENGTH_M) - 8
            for k, line in enumerate(texts[board.name]):
                canvas.setFont(BOLD if k == 0 else FONT, LABEL_PT)
                canvas.drawCentredString(cx, y, line)
                y -= _pt(LINE_M)
        draw_ruler(canvas, _pt(MARGIN_M), _pt(MARGIN_M + 0.004))
        canvas.showPage()
    canvas.save()
    return placements


# ---------------------------------------------------------------- ChArUco board


def write_charuco_sheet(path: Path, charuco: CharucoSpec, paper: str) -> tuple[float, float]:
    """The ChArUco board at 1:1, centred on one page; returns its top-left corner on the page (points)."""
    page_size = paper_size(paper)
    width_pt, height_pt = _pt(charuco.width), _pt(charuco.height)
    free_top = page_size[1] - _pt(MARGIN_M + HEADER_M)
    free_bottom = _pt(MARGIN_M + FOOTER_M)
    if width_pt > page_size[0] - 2 * _pt(MARGIN_M) or height_pt > free_top - free_bottom:
        raise ValueError(f"the ChArUco board ({charuco.width * 1e3:.0f} x {charuco.height * 1e3:.0f} mm) "
                         f"does not fit on {paper}")
    left = (page_size[0] - width_pt) / 2
    top = free_bottom + (free_top - free_bottom + height_pt) / 2
    canvas = Canvas(str(path), pagesize=page_size, pageCompression=1)
    canvas.setTitle("fidex ChArUco calibration board")
    _header(canvas, page_size, f"fidex ChArUco calibration board — {charuco.describe()}",
            "PRINT AT 100 % (actual size). Glue it flat on something rigid; measure a square and, if it is not "
            f"{charuco.square_length * 1e3:g} mm, pass --board square_mm=...,marker_mm=... to fidex intrinsics.")
    canvas.setFillColorRGB(0, 0, 0)
    square = _pt(charuco.square_length)
    path_squares = canvas.beginPath()
    for col, row in charuco.black_squares():
        path_squares.rect(left + col * square, top - (row + 1) * square, square, square)
    canvas.drawPath(path_squares, stroke=0, fill=1)
    board = charuco.board()
    for marker_id, corners in zip(board.getIds().ravel(), board.getObjPoints()):
        top_left = np.asarray(corners)[0]  # board coordinates: x right, y down from the top-left (m)
        draw_marker(canvas, marker_modules(charuco.dictionary, int(marker_id)), left + _pt(top_left[0]),
                    top - _pt(top_left[1]), _pt(charuco.marker_length))
    draw_ruler(canvas, _pt(MARGIN_M), _pt(MARGIN_M + 0.004))
    canvas.showPage()
    canvas.save()
    return left, top

"""The ChArUco calibration board: one definition for the printed sheet and `fidex intrinsics`.

A ChArUco board is a chessboard whose white squares carry ArUco markers, so every inner
chessboard corner is identified even when only part of the board is in view. The layout is
OpenCV's `cv2.aruco.CharucoBoard` (its current pattern unless `legacy_pattern`): squares
counted across (x) and down (y) as printed, markers in the white squares, ids from 0 in
OpenCV's order. Board coordinates are OpenCV's: origin at the printed top-left corner of the
chessboard, x right, y down, z into the paper (m).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


class CharucoSpecError(ValueError):
    """A ChArUco board description that OpenCV cannot build or that would not work."""


@dataclass(frozen=True)
class CharucoSpec:
    squares_x: int  # chessboard squares across, as printed
    squares_y: int  # chessboard squares down, as printed
    square_length: float  # side of one chessboard square (m)
    marker_length: float  # side of one marker's black square, border included (m)
    dictionary_name: str  # OpenCV predefined dictionary, e.g. "DICT_5X5_100"
    legacy_pattern: bool = False  # OpenCV < 4.6's layout for boards with an even number of rows

    def __post_init__(self):
        if self.squares_x < 2 or self.squares_y < 2:
            raise CharucoSpecError("a ChArUco board needs at least 2x2 squares")
        if not 0 < self.marker_length < self.square_length:
            raise CharucoSpecError("the marker must be smaller than its square (and larger than 0)")
        if not self.dictionary_name.startswith("DICT_") or not hasattr(cv2.aruco, self.dictionary_name):
            raise CharucoSpecError(f"{self.dictionary_name!r} is not an OpenCV predefined dictionary")
        markers = (self.squares_x * self.squares_y) // 2
        if markers > self.dictionary.bytesList.shape[0]:
            raise CharucoSpecError(f"{self.squares_x}x{self.squares_y} squares need {markers} markers; "
                                   f"{self.dictionary_name} has {self.dictionary.bytesList.shape[0]}")

    @property
    def dictionary(self) -> cv2.aruco.Dictionary:
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary_name))

    @property
    def width(self) -> float:
        """Printed width of the chessboard (m)."""
        return self.squares_x * self.square_length

    @property
    def height(self) -> float:
        """Printed height of the chessboard (m)."""
        return self.squares_y * self.square_length

    def board(self) -> cv2.aruco.CharucoBoard:
        board = cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length, self.marker_length,
                                       self.dictionary)
        board.setLegacyPattern(self.legacy_pattern)
        return board

    def marker_squares(self) -> list[tuple[int, int, int]]:
        """(marker id, column, row) of every marker's square, columns and rows from the printed top-left."""
        board = self.board()
        out = []
        for marker_id, corners in zip(board.getIds().ravel(), board.getObjPoints()):
            centre = np.asarray(corners)[:, :2].mean(axis=0)
            col, row = (int(v) for v in np.floor(centre / self.square_length))
            out.append((int(marker_id), col, row))
        return out

    def black_squares(self) -> list[tuple[int, int]]:
        """(column, row) of every black chessboard square: the squares that hold no marker."""
        white = {(col, row) for _, col, row in self.marker_squares()}
        return [(col, row) for row in range(self.squares_y) for col in range(self.squares_x)
                if (col, row) not in white]

    def describe(self) -> str:
        return (f"{self.squares_x}x{self.squares_y} squares of {self.square_length * 1e3:g} mm, markers "
                f"{self.marker_length * 1e3:g} mm, {self.dictionary_name}"
                f"{', legacy pattern' if self.legacy_pattern else ''}")


# The board `fidex printables` prints and `fidex intrinsics` looks for by default: 16 x 22 cm, so
# it fits A4 and Letter with 10 mm margins; 70 inner corners; 20 mm squares are ~36 px at 0.5 m
# for a 1280x720 webcam (f ~ 900 px).
DEFAULT_CHARUCO = CharucoSpec(squares_x=8, squares_y=11, square_length=0.020, marker_length=0.015,
                              dictionary_name="DICT_5X5_100")

BOARD_KEYS = {"squares": "COLSxROWS", "square_mm": "mm", "marker_mm": "mm", "dictionary": "DICT_…",
              "legacy": "0|1"}


def parse_charuco_spec(text: str, base: CharucoSpec = DEFAULT_CHARUCO) -> CharucoSpec:
    """`base` with the comma-separated key=value overrides in `text`, e.g.
    "squares=7x5,square_mm=30,marker_mm=22,dictionary=DICT_4X4_50,legacy=1"."""
    fields = {"squares_x": base.squares_x, "squares_y": base.squares_y, "square_length": base.square_length,
              "marker_length": base.marker_length, "dictionary_name": base.dictionary_name,
              "legacy_pattern": base.legacy_pattern}
    for item in filter(None, (part.strip() for part in text.split(","))):
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or key not in BOARD_KEYS:
            raise CharucoSpecError(f"board parameter {item!r}: expected KEY=VALUE with KEY one of "
                                   f"{', '.join(f'{k} ({v})' for k, v in BOARD_KEYS.items())}")
        try:
            if key == "squares":
                fields["squares_x"], fields["squares_y"] = (int(v) for v in value.lower().split("x"))
            elif key == "square_mm":
                fields["square_length"] = float(value) / 1e3
            elif key == "marker_mm":
                fields["marker_length"] = float(value) / 1e3
            elif key == "dictionary":
                fields["dictionary_name"] = value.upper()
            else:
                if value not in ("0", "1"):
                    raise ValueError
                fields["legacy_pattern"] = value == "1"
        except ValueError:
            raise CharucoSpecError(f"board parameter {item!r}: {key} takes {BOARD_KEYS[key]}") from None
    return CharucoSpec(**fields)

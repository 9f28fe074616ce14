"""Images the simulated scene is painted with, generated at build time: board faces and the table.

A board texture is the board as printed: white paper with the spec's markers, ids row-major
from the top-left. Texture pixel (0, 0) is the printed top-left, and MuJoCo's texture
coordinate (0, 0) is that pixel's outer corner, with u to the right and v down the rows.
Texels are sized so every marker's modules and every gap span whole texels whenever the
spec's lengths allow it, so edges land where the spec puts them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fidex_graph.model.exoskeleton import BoardSpec

MAX_TEXEL_M = 0.0002  # texels no larger than this: a pixel covers 0.5 mm of a board at 0.45 m with f = 900 px
MAX_TEXELS_PER_MODULE = 64
GRID_FIT_TOLERANCE = 1e-3  # gap length off a whole number of texels by at most this (texels)


@dataclass(frozen=True)
class BoardTexture:
    image: np.ndarray  # (rows, cols) uint8, 255 paper; top row is the printed top
    texcoords: np.ndarray  # (4, 2) MuJoCo (u, v) of the board's outline corners, OpenCV corner order
    texel_m: float  # side of one texel on the board (m)
    placement_error_m: float  # largest distance of a marker edge from where the spec puts it (m)


def _texels_per_module(module_m: float, separation_m: float) -> int:
    """The fewest texels per marker module that are small enough and fit the gaps; else the
    fewest small enough ones."""
    small_enough = [k for k in range(1, MAX_TEXELS_PER_MODULE + 1) if module_m / k <= MAX_TEXEL_M]
    if not small_enough:
        return MAX_TEXELS_PER_MODULE
    for k in small_enough:
        gap = separation_m / (module_m / k)
        if abs(gap - round(gap)) < GRID_FIT_TOLERANCE:
            return k
    return small_enough[0]


def board_texture(board: BoardSpec, dictionary: cv2.aruco.Dictionary, ink_level: float) -> BoardTexture:
    """The printed face of `board` over its whole outline; ink at `ink_level` of the paper's brightness."""
    modules = dictionary.markerSize + 2  # one-module black border each side
    texels_per_module = _texels_per_module(board.marker_length / modules, board.marker_separation)
    texel = board.marker_length / modules / texels_per_module
    marker_px = modules * texels_per_module
    margin_x = int(np.ceil((board.outline - board.grid_width) / 2 / texel - 1e-9))
    margin_y = int(np.ceil((board.outline - board.grid_height) / 2 / texel - 1e-9))
    cols = int(round(board.grid_width / texel)) + 2 * margin_x
    rows = int(round(board.grid_height / texel)) + 2 * margin_y
    left, top = -board.grid_width / 2 - margin_x * texel, board.grid_height / 2 + margin_y * texel
    image = np.full((rows, cols), 255, np.uint8)
    ink = int(round(255 * ink_level))
    error = 0.0
    for marker_id, corners in zip(board.ids, board.marker_corners()):
        exact = np.array([(corners[0, 0] - left) / texel, (top - corners[0, 1]) / texel])
        col, row = np.round(exact).astype(int)
        error = max(error, float(np.abs(exact - (col, row)).max()) * texel)
        marker = cv2.aruco.generateImageMarker(dictionary, marker_id, marker_px, borderBits=1)
        image[row:row + marker_px, col:col + marker_px] = np.where(marker > 127, 255, ink).astype(np.uint8)
    outline = board.outline_corners()
    texcoords = np.stack([(outline[:, 0] - left) / (cols * texel), (top - outline[:, 1]) / (rows * texel)], axis=1)
    return BoardTexture(image, texcoords, texel, error)


def table_texture(rgb: tuple[float, float, float], seed: int, size: tuple[int, int] = (512, 640)) -> np.ndarray:
    """A table-like RGB uint8 image (rows, cols, 3): `rgb` under smooth blotches and fine grain."""
    rng = np.random.default_rng(seed)
    rows, cols = size
    blotches = cv2.resize(rng.uniform(-0.15, 0.15, (5, 6)), (cols, rows), interpolation=cv2.INTER_CUBIC)
    grain = cv2.resize(rng.uniform(-0.06, 0.06, (rows // 4, cols // 4)), (cols, rows), interpolation=cv2.INTER_LINEAR)
    shade = 1.0 + blotches + grain
    return np.clip(255.0 * shade[:, :, None] * np.asarray(rgb)[None, None, :], 0, 255).astype(np.uint8)


def png_bytes(image: np.ndarray) -> bytes:
    """`image` (grey, or RGB as MuJoCo reads it) encoded as PNG."""
    bgr = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    ok, encoded = cv2.imencode(".png", bgr)
    if not ok:
        raise ValueError("PNG encoding failed")
    return encoded.tobytes()

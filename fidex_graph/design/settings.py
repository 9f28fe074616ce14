"""What a layout is designed for (`DesignSettings`: camera, board sizes, checks) and the board a
candidate proposes (`Candidate`). Frames and units as everywhere: metres, radians, 4x4 `parent_T_child`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from fidex_graph.model.exoskeleton import DEFAULT_MARGIN_M, BoardSpec
from fidex_graph.synthetic.scenes import DEFAULT_DISTANCE_M


class DesignError(ValueError):
    """No layout can be designed as asked."""


@dataclass(frozen=True)
class DesignSettings:
    dictionary: str = "DICT_6X6_250"
    focal_px: float = 900.0  # the camera the boards are sized and the views rendered for
    image_size: tuple[int, int] = (1280, 720)
    distance_m: tuple[float, float] = DEFAULT_DISTANCE_M  # camera distances of the views; sizes use the far end
    min_marker_px: float = 16.0  # a marker spans at least this at the far distance
    detect_px: float = 12.0  # markers under this are lost (docs/detector.md)
    max_view_angle_deg: float = 65.0  # boards seen more obliquely are lost (docs/detector.md)
    link_grid: int = 3  # markers a side on a link's board
    root_grid: int = 6  # markers a side on the root's board
    standoff_m: float = 0.0015  # the board square's clearance over its link
    # A mount can reach the link where it is within max_gap_m of the square; at least this share of
    # the square must be (the published SO-100 boards overhang their links: 10-33 % lie within 10 mm).
    max_gap_m: float = 0.010
    supported_share: float = 0.15
    sweep_clearance_m: float = 0.002  # neighbours turned through their range keep this far from the board
    views: int = 1000
    corner_sigma_px: float = 0.5
    observable_deg: float = 1.0  # a joint is observable in a view when its bound is under this
    seed: int = 0

    def __post_init__(self):
        if self.min_marker_px <= 0 or self.focal_px <= 0 or self.views < 1:
            raise DesignError("min_marker_px, focal_px and views must be positive")
        if not 0 < self.distance_m[0] <= self.distance_m[1]:
            raise DesignError("distance_m must be (near, far) with 0 < near <= far")
        if self.link_grid < 1 or self.root_grid < 1:
            raise DesignError("link_grid and root_grid must be at least 1")
        if not (self.dictionary.startswith("DICT_") and hasattr(cv2.aruco, self.dictionary)):
            raise DesignError(f"{self.dictionary!r} is not an OpenCV predefined ArUco dictionary (e.g. DICT_6X6_250)")

    @property
    def marker_length(self) -> float:
        """Marker side (m), rounded up to 0.1 mm."""
        return math.ceil(self.min_marker_px * self.distance_m[1] / self.focal_px * 1e4 - 1e-9) / 1e4

    def board_shape(self, grid: int) -> tuple[float, float, float]:
        """(marker_length, marker_separation, outline) of a grid x grid board (m)."""
        marker = self.marker_length
        separation = round(marker / 10, 6)
        return marker, separation, grid * (marker + separation) - separation + 2 * DEFAULT_MARGIN_M


@dataclass(frozen=True)
class Candidate:
    link: str
    link_T_board: np.ndarray  # 4x4 (m)
    grid: int
    origin: str  # where it came from, for the printout: "facet 3", "table -90 deg"

    def board(self, name: str, ids: tuple[int, ...], settings: DesignSettings) -> BoardSpec:
        marker, separation, outline = settings.board_shape(self.grid)
        return BoardSpec(name, self.link, self.grid, self.grid, marker, separation, ids, self.link_T_board, outline)

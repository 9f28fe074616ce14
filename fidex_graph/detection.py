"""ArUco marker detection, tuned for small, tightly packed exoskeleton markers.

(docstring with measured numbers to come)
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from fidex_graph.exoskeleton import ExoskeletonSpec

REFINEMENTS = {
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}

# DetectorParameters that differ from OpenCV's defaults. Sizes in pixels are those of the
# (upscaled) image the detector runs on.
TUNED_PARAMETERS: dict[str, float | int | bool] = {}
DEFAULT_UPSCALE = 1.0
# Board recovery: a rejected candidate becomes a missing marker of a board when all its corners
# lie within this of where the board's detected markers put that marker (px)...
RECOVERY_MAX_CORNER_DISTANCE_PX = 5.0
# ...and fewer than this fraction of the dictionary's correctable bits disagree with its code.
RECOVERY_ERROR_CORRECTION_RATE = 1.6


@dataclass(frozen=True)
class MarkerDetection:
    marker_id: int
    corners: np.ndarray  # (4, 2) image pixels, OpenCV corner order, as detected (distorted)


class MarkerDetector:
    """An ArUco detector for one exoskeleton, reporting corners in the input image's pixels.

    It runs on the image enlarged `upscale` times, and with `recover` it looks again among
    the rejected candidates for the missing markers of every board it has seen.
    """

    def __init__(self, spec: ExoskeletonSpec, parameters: cv2.aruco.DetectorParameters,
                 upscale: float = 1.0, recover: bool = True):
        if not upscale >= 1.0:
            raise ValueError(f"upscale must be >= 1, not {upscale}")
        self.upscale = upscale
        refine = cv2.aruco.RefineParameters(RECOVERY_MAX_CORNER_DISTANCE_PX * upscale,
                                            RECOVERY_ERROR_CORRECTION_RATE, True)
        self._aruco = cv2.aruco.ArucoDetector(spec.dictionary, parameters, refine)
        self._boards = [cv2.aruco.Board([c.astype(np.float32) for c in board.marker_corners()],
                                        spec.dictionary, np.array(board.ids))
                        for board in spec.boards] if recover else []

    def detect(self, grey: np.ndarray) -> tuple[list[np.ndarray], np.ndarray | None]:
        """Corners (each (4, 2), input-image pixels) and ids (n,) or None, in OpenCV's order."""
        if self.upscale != 1.0:
            grey = cv2.resize(grey, None, fx=self.upscale, fy=self.upscale, interpolation=cv2.INTER_LINEAR)
        corners, ids, rejected = self._aruco.detectMarkers(grey)
        if ids is not None:
            for board in self._boards:
                corners, ids, rejected, _ = self._aruco.refineDetectedMarkers(grey, board, corners, ids, rejected)
        corners = [c.reshape(4, 2).astype(float) for c in corners]
        if self.upscale != 1.0:
            # cv2.resize centres enlarged pixel x at (x + 0.5) / upscale - 0.5 in the input image.
            corners = [(c + 0.5) / self.upscale - 0.5 for c in corners]
        return corners, ids


def make_detector(spec: ExoskeletonSpec, refinement: str = "contour", *, upscale: float = DEFAULT_UPSCALE,
                  parameters: Mapping[str, float | int | bool] | None = None, recover: bool = True) -> MarkerDetector:
    """A detector for the spec's dictionary and boards.

    `parameters` overrides OpenCV's DetectorParameters by attribute name; None means
    TUNED_PARAMETERS, {} means OpenCV's own defaults.
    """
    if refinement not in REFINEMENTS:
        raise ValueError(f"unknown corner refinement {refinement!r} (choose from {', '.join(REFINEMENTS)})")
    params = cv2.aruco.DetectorParameters()
    for name, value in (TUNED_PARAMETERS if parameters is None else parameters).items():
        if not hasattr(params, name):
            raise ValueError(f"cv2.aruco.DetectorParameters has no attribute {name!r}")
        setattr(params, name, value)
    params.cornerRefinementMethod = REFINEMENTS[refinement]
    return MarkerDetector(spec, params, upscale, recover)


def detect_markers(detector: MarkerDetector, image: np.ndarray) -> list[MarkerDetection]:
    """All markers of the detector's dictionary in a BGR or grey image, corners in its pixels."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids = detector.detect(grey)
    if ids is None:
        return []
    return [MarkerDetection(int(i), c) for i, c in zip(ids.ravel(), corners)]

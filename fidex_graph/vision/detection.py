"""ArUco marker detection, tuned for small, tightly packed exoskeleton markers.

The defaults were chosen by measurement with scripts/measure_detector.py (full tables in
docs/detector.md): 30 rendered SO-100 scenes at 1280x720 with markers of 14-25 px and ~2 px
gaps, scored against the exact projected corners, on a 2-core x86_64 machine with OpenCV 5.1.
Adding the defaults one at a time (found: detected / projected markers, occluded ones
included; debiased: median corner error after removing one inward shift per image, which
the estimator models as an unknown; default render blur 0.6 px and noise 2, hard render
blur 1.0 px and noise 4; ms: median detection time per image):

| configuration                        | found  | hard   | debiased px | hard | ms  | hard |
|--------------------------------------|--------|--------|-------------|------|-----|------|
| OpenCV defaults, CONTOUR refinement  | 64.2 % | 11.5 % | 0.23        | 0.34 | 4.0 | 3.2  |
| + board recovery                     | 74.6 % | 20.4 % | 0.25        | 0.46 | 4.9 | 3.5  |
| + bits read at cell centres          | 76.7 % | 24.6 % | 0.25        | 0.41 | 4.6 | 3.5  |
| + adaptiveThreshConstant 5           | 79.2 % | 32.9 % | 0.25        | 0.39 | 5.0 | 8.4  |
| + threshold windows 3, 5, 7 (these)  | 78.6 % | 39.1 % | 0.25        | 0.39 | 4.3 | 8.2  |

None of these reports a false id; the mean inward shift goes from +0.92 to +0.87 px (hard
render +1.17 to +1.15). Another 30 scenes (seed 1) went from 54.9 to 75.6 % (hard 12.1 to 33.1 %).
- Board recovery: a third of the missed markers give a candidate quad whose bits fail to
  decode. Where a board's detected markers predict one of its markers, OpenCV's
  refineDetectedMarkers accepts a candidate there with a few more wrong bits. Recovered
  markers keep unrefined corners (OpenCV refines them only for SUBPIX): hence 0.25 px.
- Bits read at cell centres: perspectiveRemovePixelPerCell 3 with IgnoredMargin 0.34 reads
  each bit from the one pixel at its cell's centre instead of averaging a whole cell whose
  edges are blurred into the neighbouring ~2 px modules.
- Threshold: windows wider than the gaps between markers (~2 px) and the paper margin
  around a grid (~3 px) merge neighbouring markers into one blob, and a lower constant keeps
  more of a blurred border as ink, so its contour stays closed.
Rejected: errorCorrectionRate 0.8 (+0.3 points here, +1.2 hard, but 1.6 false accepts per
1000 random bit squares instead of none); detecting on a 2x upscaled image (75 %, twice the
time, though 0.19 px debiased); APRILTAG refinement (52 % where CONTOUR finds 75 % on the
same 5 scenes, 0.62 px debiased, 200-330 ms an image); SUBPIX and NONE refinement (0.48 and
0.43 px debiased).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np

from fidex_graph.model.exoskeleton import ExoskeletonSpec

REFINEMENTS = {
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "none": cv2.aruco.CORNER_REFINE_NONE,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
}

# DetectorParameters that differ from OpenCV's defaults (why: the module docstring).
TUNED_PARAMETERS: dict[str, float | int | bool] = {
    "adaptiveThreshWinSizeMin": 3,
    "adaptiveThreshWinSizeMax": 7,
    "adaptiveThreshWinSizeStep": 2,
    "adaptiveThreshConstant": 5,
    "perspectiveRemovePixelPerCell": 3,
    "perspectiveRemoveIgnoredMarginPerCell": 0.34,
}
# Board recovery takes a rejected candidate as a board's missing marker when every corner lies
# within this of where the board's detected markers put it (px; the next marker is >= 12 px away)...
RECOVERY_MAX_CORNER_DISTANCE_PX = 5.0
# ...and fewer than this times the dictionary's correctable bits (5 for 6x6) disagree with the
# marker's code: up to 7 of 36, still 4 short of the 11 bits between any two codes.
RECOVERY_ERROR_CORRECTION_RATE = 1.6


@dataclass(frozen=True)
class MarkerDetection:
    marker_id: int
    corners: np.ndarray  # (4, 2) image pixels, OpenCV corner order, as detected (distorted)
    # Found by board recovery: its corners skipped CONTOUR refinement, ~2x the random error.
    recovered: bool = False


class MarkerDetector:
    """An ArUco detector for one exoskeleton's dictionary, optionally recovering board markers."""

    def __init__(self, spec: ExoskeletonSpec, parameters: cv2.aruco.DetectorParameters, recover: bool = True):
        self.spec = spec
        refine = cv2.aruco.RefineParameters(RECOVERY_MAX_CORNER_DISTANCE_PX, RECOVERY_ERROR_CORRECTION_RATE, True)
        self._aruco = cv2.aruco.ArucoDetector(spec.dictionary, parameters, refine)
        # Only the layout in the board plane matters: recovery maps it by a homography.
        self._boards = [cv2.aruco.Board([c.astype(np.float32) for c in board.marker_corners()],
                                        spec.dictionary, np.array(board.ids))
                        for board in spec.boards] if recover else []

    def detect(self, grey: np.ndarray) -> tuple[list[np.ndarray], np.ndarray | None, int]:
        """Corners (each (4, 2), px), ids (n, 1) or None as OpenCV returns them, and how many of
        them came from the first pass (the rest were recovered)."""
        corners, ids, rejected = self._aruco.detectMarkers(grey)
        first_pass = 0 if ids is None else len(ids)
        if ids is not None:
            for board in self._boards:
                corners, ids, rejected, _ = self._aruco.refineDetectedMarkers(grey, board, corners, ids, rejected)
        return [c.reshape(4, 2).astype(float) for c in corners], ids, first_pass


def make_detector(spec: ExoskeletonSpec, refinement: str = "contour", *,
                  parameters: Mapping[str, float | int | bool] | None = None, recover: bool = True) -> MarkerDetector:
    """A detector for the spec's dictionary and boards.

    `parameters` sets cv2.aruco.DetectorParameters attributes by name on top of OpenCV's
    defaults; None means TUNED_PARAMETERS. `recover` turns board recovery on.
    """
    if refinement not in REFINEMENTS:
        raise ValueError(f"unknown corner refinement {refinement!r} (choose from {', '.join(REFINEMENTS)})")
    params = cv2.aruco.DetectorParameters()
    for name, value in (TUNED_PARAMETERS if parameters is None else parameters).items():
        if not hasattr(params, name):
            raise ValueError(f"cv2.aruco.DetectorParameters has no attribute {name!r}")
        setattr(params, name, value)
    params.cornerRefinementMethod = REFINEMENTS[refinement]
    return MarkerDetector(spec, params, recover)


def detect_markers(detector: MarkerDetector, image: np.ndarray) -> list[MarkerDetection]:
    """All markers of the detector's dictionary in a BGR or grey image."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, first_pass = detector.detect(grey)
    if ids is None:
        return []
    # refineDetectedMarkers appends what it recovers after the markers it was given.
    return [MarkerDetection(int(i), c, k >= first_pass) for k, (i, c) in enumerate(zip(ids.ravel(), corners))]

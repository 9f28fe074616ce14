"""ArUco marker detection, tuned for small, tightly packed exoskeleton markers.

The defaults were chosen by measurement (tools/measure_detector.py, docs/estimator.md):
CONTOUR refinement has the smallest random corner error on these 14-25 px markers; its
common inward bias is left to the estimator, which models it as one unknown per image.
"""

from __future__ import annotations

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


@dataclass(frozen=True)
class MarkerDetection:
    marker_id: int
    corners: np.ndarray  # (4, 2) image pixels, OpenCV corner order, as detected (distorted)


def make_detector(spec: ExoskeletonSpec, refinement: str = "contour") -> cv2.aruco.ArucoDetector:
    if refinement not in REFINEMENTS:
        raise ValueError(f"unknown corner refinement {refinement!r} (choose from {', '.join(REFINEMENTS)})")
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = REFINEMENTS[refinement]
    return cv2.aruco.ArucoDetector(spec.dictionary, params)


def detect_markers(detector: cv2.aruco.ArucoDetector, image: np.ndarray) -> list[MarkerDetection]:
    """All markers of the detector's dictionary in a BGR or grey image."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    corners, ids, _ = detector.detectMarkers(grey)
    if ids is None:
        return []
    return [MarkerDetection(int(i), c.reshape(4, 2).astype(float)) for i, c in zip(ids.ravel(), corners)]

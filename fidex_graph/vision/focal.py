"""A first focal length from the boards alone, for images from an uncalibrated camera.

With square pixels, no skew and the principal point at the image centre, each board's
homography H = K [r1 r2 t] gives two linear constraints on w = 1/f^2 (r1 . r2 = 0 and
|r1| = |r2|), as in Zhang's calibration. Boards seen face-on carry no information and get
no weight in the least-squares fit; the graph then refines f with every corner.
"""

from __future__ import annotations

import cv2
import numpy as np

from fidex_graph.vision.board_observation import BoardObservation

MIN_POINTS = 12


def focal_from_boards(observations: list[BoardObservation], width: int, height: int) -> float | None:
    """Focal length (px) or None when no board constrains it."""
    centre = np.array([(width - 1) / 2, (height - 1) / 2])
    rows_a, rows_b = [], []
    for observation in observations:
        board_xy = observation.board_p.reshape(-1, 3)[:, :2]
        pixels = observation.pixels.reshape(-1, 2) - centre
        if len(board_xy) < MIN_POINTS:
            continue
        homography, _ = cv2.findHomography(board_xy, pixels)
        if homography is None:
            continue
        h = homography / np.linalg.norm(homography[:, :2])
        h1, h2 = h[:, 0], h[:, 1]
        # Each row: a * w + b = 0, with w = 1 / f^2.
        rows_a += [h1[0] * h2[0] + h1[1] * h2[1], h1[0] ** 2 + h1[1] ** 2 - h2[0] ** 2 - h2[1] ** 2]
        rows_b += [h1[2] * h2[2], h1[2] ** 2 - h2[2] ** 2]
    if not rows_a:
        return None
    a, b = np.array(rows_a), np.array(rows_b)
    denominator = a @ a
    if denominator <= 0:
        return None
    w = -(a @ b) / denominator
    return float(1 / np.sqrt(w)) if w > 0 else None

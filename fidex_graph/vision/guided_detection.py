"""Guided detection: look again for the markers a predicted robot state says should be in view.

A tracker predicts the camera pose and the joint angles before it sees a frame. Then

    expected = expected_markers(spec, model, camera, base_T_camera, angles)
        # {marker id: (4, 2) predicted corners}: distorted image px, OpenCV corner order
    found = detect_markers(detector, image)                 # the first pass, as always
    extra = guided_detect(detector, image, expected, found)
        # [MarkerDetection]: only ids of `expected` that `found` lacks, full-image px

and `found + extra` goes to `group_by_board`. Keyword options: `max_view_angle_deg` and
`margin_px` of expected_markers, `settings` (GuidedSettings) of guided_detect. Pure
numpy/OpenCV, no I/O.

On 80 MuJoCo scenes with a tracker-like prediction (joints 0.5 deg, camera 2 mm and 0.1 deg
off) it raised the share of visible markers found from 62-66 % to 84-85 % (88-94 % of those
within 65 deg of face-on), with no false id and corners as accurate as the first pass's.

Each board with missing markers is searched once (every step measured on MuJoCo renders with
scripts/measure_guided_detection.py; docs/detector.md has the tables and the command):

1. The board's predictions follow its first-pass markers: they move by the median offset
   between those markers' detected and predicted corners, since most of a state error moves a
   board as a whole.
2. One crop covers the board's missing markers (and its nearest found marker, for step 6),
   `max_corner_offset` of a marker side plus CROP_BORDER_PX around them. It is sharpened (an
   unsharp mask about as wide as the image's blur) and enlarged 3x (bicubic): blur closes the
   ~2 px gaps between small markers, so most missed markers never become a candidate quad.
3. OpenCV's detector runs on it with the first pass's settings, threshold windows of 7, 13 and
   19 px for the enlarged crop, and error correction of 5 bits instead of 3, with a dictionary
   of only the board's missing and found ids: no other id can come out, and a code 5 bits off
   is still 6 bits from any other code of DICT_6X6_250 in any rotation (11 apart).
4. A detection counts only when every corner lies within `max_corner_offset` (half) of the
   marker's predicted side from its prediction, along each of the marker's side directions: a
   neighbouring marker sits one pitch (1.1 sides) away along one of them, and the right marker
   read a quarter turn off moves every corner a full side.
5. Board recovery runs in the crop as in the first pass (refineDetectedMarkers with the board's
   layout): what it adds keeps unrefined corners and is flagged `recovered` (its corners are as
   noisy as the first pass's recovered ones).
6. The enlarged, sharpened crop puts corners about half a pixel less far inside their marker
   than the first pass does, and the estimator fits one inward corner shift per image. So each
   crop re-detects the board's first-pass markers it holds, and all guided corners move inward
   by the median gap between the two detectors on those markers (when no crop holds one, it is
   measured on the image's largest first-pass marker). Guided corners then share the first
   pass's shift; the rest of their error is as small as first-pass corners', so refined guided
   markers are not flagged `recovered`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fidex_graph.vision import board_visibility
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.detection import (RECOVERY_ERROR_CORRECTION_RATE, RECOVERY_MAX_CORNER_DISTANCE_PX, REFINEMENTS,
                                          TUNED_PARAMETERS, MarkerDetection, MarkerDetector)
from fidex_graph.model.exoskeleton import BoardSpec, ExoskeletonSpec
from fidex_graph.model.robot_model import RobotModel

# OpenCV drops candidates within 3 px of the image border (DetectorParameters.minDistanceToBorder).
EDGE_MARGIN_PX = 3.0
# Boards seen further off face-on are not searched: guided detection found 11-40 % of the visible
# markers at 65-70 deg and at most 2 % beyond, and searching up to 80 deg added 0.3 points of recall,
# 10 % more time and 2 markers whose corners were 3-4.6 px off (a board 77 deg off face-on;
# docs/detector.md).
GUIDED_MAX_VIEW_ANGLE_DEG = 70.0
# The first pass's threshold windows (3, 5, 7 px) times about the upscale, and 5 correctable bits.
GUIDED_PARAMETERS: dict[str, float | int | bool] = {
    **TUNED_PARAMETERS,
    "adaptiveThreshWinSizeMin": 7,
    "adaptiveThreshWinSizeMax": 19,
    "adaptiveThreshWinSizeStep": 6,
    "errorCorrectionRate": 1.0,
}
CROP_BORDER_PX = 4.0  # crop margin beyond the tolerance: a marker's white surround and OpenCV's border rule
SAME_MARKER_PX = 2.0  # a crop detection this close (every corner) to a first-pass marker is that marker


@dataclass(frozen=True)
class GuidedSettings:
    upscale: int = 3  # each crop is enlarged this many times (bicubic)
    sharpen_amount: float = 2.0  # unsharp mask before enlarging: crop + amount x (crop - blurred); 0: off
    sharpen_sigma_px: float = 1.0  # the blur it subtracts (image px), about the renders' blur
    parameters: dict = field(default_factory=lambda: dict(GUIDED_PARAMETERS))  # cv2.aruco.DetectorParameters
    # Every corner of a guided detection within this fraction of the marker's predicted side of its
    # prediction, along each side direction (the module docstring, step 4).
    max_corner_offset: float = 0.5
    recover: bool = True  # board recovery in each crop (step 5)
    follow_found: bool = True  # move a board's predictions with its first-pass markers (step 1)
    match_inward_shift: bool = True  # move guided corners onto the first pass's inward shift (step 6)

    def __post_init__(self):
        if self.upscale < 1 or self.sharpen_amount < 0 or self.sharpen_sigma_px <= 0:
            raise ValueError("upscale must be >= 1, sharpen_amount >= 0 and sharpen_sigma_px > 0")
        if not 0 < self.max_corner_offset < 0.55:  # half the pitch between neighbouring markers
            raise ValueError("max_corner_offset must be in (0, 0.55): beyond, a neighbour could pass")
        unknown = [name for name in self.parameters if not hasattr(cv2.aruco.DetectorParameters(), name)]
        if unknown:
            raise ValueError(f"cv2.aruco.DetectorParameters has no attribute {unknown[0]!r}")


def expected_markers(spec: ExoskeletonSpec, model: RobotModel, camera: CameraIntrinsics, base_T_camera: np.ndarray,
                     angles: np.ndarray, *, max_view_angle_deg: float = GUIDED_MAX_VIEW_ANGLE_DEG,
                     margin_px: float = EDGE_MARGIN_PX) -> dict[int, np.ndarray]:
    """Marker id -> (4, 2) predicted corners (distorted image px, OpenCV corner order) of the markers
    the camera should see at this state.

    `base_T_camera` is the OpenCV camera's pose (4x4, m) in the robot base frame, `angles` the
    joint angles (rad, model order). A marker is expected when its board faces the camera within
    `max_view_angle_deg` (board_visibility.MAX_FACING_ANGLE_DEG is the project's "facing"), it is
    in front of the camera and each corner lies at least `margin_px` inside the image. Occlusion
    (by the arm or by another board) is not predicted.
    """
    poses = board_visibility.camera_T_boards(spec, model, base_T_camera, angles)
    out = {}
    for board in spec.boards:
        if board_visibility.faces_camera(poses[board.name], max_view_angle_deg):
            out.update(board_visibility.board_marker_pixels(board, poses[board.name], camera, margin_px))
    return out


def guided_detect(detector: MarkerDetector, image: np.ndarray, expected: dict[int, np.ndarray],
                  found: list[MarkerDetection], *,
                  settings: GuidedSettings = GuidedSettings()) -> list[MarkerDetection]:
    """The markers of `expected` (id -> predicted (4, 2) corners, image px) that `found` lacks and a
    search around their predictions finds: full-image px, at most one per id.

    `image` is BGR or grey, `found` the first pass's detections of it (detect_markers with the
    same `detector`). Refined detections leave `recovered` False, board recovery's set it.
    """
    spec = detector.spec
    found_corners = {d.marker_id: d.corners for d in found}
    lookup = spec.marker_lookup()
    missing_by_board: dict[int, list[int]] = {}
    for marker_id in expected:
        if marker_id not in found_corners and marker_id in lookup:
            missing_by_board.setdefault(lookup[marker_id][0], []).append(marker_id)
    params = cv2.aruco.DetectorParameters()
    for name, value in settings.parameters.items():
        setattr(params, name, value)
    params.cornerRefinementMethod = REFINEMENTS["contour"]
    detections: list[MarkerDetection] = []
    inward_gaps: list[float] = []  # crop minus first-pass inward shift of the same markers (px)
    for board_index, missing in missing_by_board.items():
        board = spec.boards[board_index]
        predicted = {i: expected[i] for i in missing}
        if settings.follow_found:
            predicted = _follow_found_markers(board, predicted, expected, found_corners)
        board_found = {i: found_corners[i] for i in board.ids if i in found_corners}
        new, gaps = _search_board(spec, board, image, predicted, board_found, params, settings)
        detections += new
        inward_gaps += gaps
    if not settings.match_inward_shift or not detections:
        return detections
    if not inward_gaps and found_corners:
        inward_gaps = _gaps_on_largest_found(spec, image, found_corners, params, settings)
    if not inward_gaps:  # the first pass found nothing of the spec's: there is no shift to match
        return detections
    gap = float(np.median(inward_gaps))
    return [MarkerDetection(d.marker_id, d.corners - gap * _inward(d.corners), d.recovered) for d in detections]


# ---------------------------------------------------------------- one board


def _follow_found_markers(board: BoardSpec, predicted: dict[int, np.ndarray], expected: dict[int, np.ndarray],
                          found_corners: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """`predicted` moved by the median offset of the board's found markers from their predictions."""
    offsets = [found_corners[i] - expected[i] for i in board.ids if i in found_corners and i in expected]
    if not offsets:
        return predicted
    shift = np.median(np.concatenate(offsets), axis=0)
    return {i: corners + shift for i, corners in predicted.items()}


def _search_board(spec: ExoskeletonSpec, board: BoardSpec, image: np.ndarray, predicted: dict[int, np.ndarray],
                  board_found: dict[int, np.ndarray], params: cv2.aruco.DetectorParameters,
                  settings: GuidedSettings) -> tuple[list[MarkerDetection], list[float]]:
    """New detections of the board's `predicted` markers, and the inward-shift gaps measured on
    re-detections of its `board_found` ones."""
    corners = np.array(list(predicted.values()))  # (n, 4, 2)
    points = corners.reshape(-1, 2)
    if board_found and settings.match_inward_shift:
        centre = points.mean(axis=0)
        nearest = min(board_found.values(), key=lambda c: np.linalg.norm(c.mean(axis=0) - centre))
        points = np.concatenate([points, nearest])
    crop = _Crop.around(image, points, settings.max_corner_offset * _sides(corners).max() + CROP_BORDER_PX, settings)
    if crop is None:
        return [], []
    search_ids = list(predicted) + [i for i, c in board_found.items() if crop.contains(c)]
    dictionary = _sub_dictionary(spec, search_ids)
    aruco = cv2.aruco.ArucoDetector(dictionary, params, cv2.aruco.RefineParameters(
        RECOVERY_MAX_CORNER_DISTANCE_PX * settings.upscale, RECOVERY_ERROR_CORRECTION_RATE, True))
    try:
        large_corners, ids, rejected = aruco.detectMarkers(crop.large)
        if ids is None:
            return [], []
        refined = len(ids)
        if settings.recover:  # appends what it recovers after the markers it was given
            layout = _sub_board(board, search_ids, dictionary)
            large_corners, ids, _, _ = aruco.refineDetectedMarkers(crop.large, layout, large_corners, ids, rejected)
    except cv2.error:  # CONTOUR refinement asserts on some degenerate contours; the board is skipped
        return [], []
    new, gaps = [], []
    for index, (corners_large, k) in enumerate(zip(large_corners, ids.ravel())):
        marker_id = search_ids[int(k)]
        pixels = crop.to_image(corners_large)
        if marker_id in board_found:
            if index < refined:
                gaps += _inward_gap(pixels, board_found[marker_id])
        elif _near_prediction(pixels, predicted[marker_id], settings.max_corner_offset) \
                and all(d.marker_id != marker_id for d in new):
            new.append(MarkerDetection(marker_id, pixels, recovered=index >= refined))
    return new, gaps


def _gaps_on_largest_found(spec: ExoskeletonSpec, image: np.ndarray, found_corners: dict[int, np.ndarray],
                           params: cv2.aruco.DetectorParameters, settings: GuidedSettings) -> list[float]:
    """The inward-shift gap measured by re-detecting the image's largest first-pass marker alone."""
    in_spec = {i: c for i, c in found_corners.items() if i in spec.marker_lookup()}
    if not in_spec:
        return []
    marker_id, first = max(in_spec.items(), key=lambda item: _sides(item[1]).mean())
    crop = _Crop.around(image, first, settings.max_corner_offset * _sides(first).mean() + CROP_BORDER_PX, settings)
    if crop is None:
        return []
    try:
        large_corners, ids, _ = cv2.aruco.ArucoDetector(_sub_dictionary(spec, [marker_id]), params).detectMarkers(
            crop.large)
    except cv2.error:
        return []
    return [gap for corners in (large_corners if ids is not None else []) for gap in
            _inward_gap(crop.to_image(corners), first)]


def _inward_gap(crop_pixels: np.ndarray, first_pixels: np.ndarray) -> list[float]:
    """[How much further inside its marker the crop puts the corners than the first pass (px, mean
    over corners)], or [] when the two are not the same marker."""
    if np.any(np.linalg.norm(crop_pixels - first_pixels, axis=1) > SAME_MARKER_PX):
        return []
    return [float(np.mean(np.sum((crop_pixels - first_pixels) * _inward(first_pixels), axis=1)))]


# ---------------------------------------------------------------- helpers


class _Crop:
    """A sharpened, enlarged grey crop [u0, u1) x [v0, v1) of the image."""

    def __init__(self, large: np.ndarray, u0: int, v0: int, u1: int, v1: int, upscale: int):
        self.large, self.u0, self.v0, self.u1, self.v1, self.upscale = large, u0, v0, u1, v1, upscale

    @classmethod
    def around(cls, image: np.ndarray, points: np.ndarray, margin_px: float,
               settings: GuidedSettings) -> "_Crop | None":
        """The crop holding `points` (N, 2, image px) with `margin_px` around them, or None when too small."""
        height, width = image.shape[:2]
        u0, v0 = np.maximum(np.floor(points.min(axis=0) - margin_px).astype(int), 0)
        u1, v1 = np.minimum(np.ceil(points.max(axis=0) + margin_px).astype(int) + 1, (width, height))
        if u1 - u0 < 8 or v1 - v0 < 8:
            return None
        crop = image[v0:v1, u0:u1]
        grey = crop if crop.ndim == 2 else cv2.cvtColor(crop, cv2.COLOR_BGR2GRAY)
        if settings.sharpen_amount > 0:
            blurred = cv2.GaussianBlur(grey, (0, 0), settings.sharpen_sigma_px)
            grey = cv2.addWeighted(grey, 1.0 + settings.sharpen_amount, blurred, -settings.sharpen_amount, 0)
        large = cv2.resize(grey, None, fx=settings.upscale, fy=settings.upscale, interpolation=cv2.INTER_CUBIC)
        return cls(large, int(u0), int(v0), int(u1), int(v1), settings.upscale)

    def to_image(self, large_corners: np.ndarray) -> np.ndarray:
        """(4, 2) image px of corners in the enlarged crop (cv2.resize centres enlarged pixel x at
        (x + 0.5) / upscale - 0.5 of the crop)."""
        return (large_corners.reshape(4, 2).astype(float) + 0.5) / self.upscale - 0.5 + (self.u0, self.v0)

    def contains(self, corners: np.ndarray) -> bool:
        return bool(np.all((corners >= (self.u0, self.v0)) & (corners <= (self.u1 - 1, self.v1 - 1))))


def _sub_dictionary(spec: ExoskeletonSpec, marker_ids: list[int]) -> cv2.aruco.Dictionary:
    """The spec's dictionary cut down to `marker_ids`: the detector's id k is marker_ids[k]."""
    full = spec.dictionary
    return cv2.aruco.Dictionary(full.bytesList[marker_ids], full.markerSize, full.maxCorrectionBits)


def _sub_board(board: BoardSpec, marker_ids: list[int], dictionary: cv2.aruco.Dictionary) -> cv2.aruco.Board:
    """The board's layout of `marker_ids` (all on `board`), numbered as `_sub_dictionary` numbers them."""
    index = {marker_id: k for k, marker_id in enumerate(board.ids)}
    corners = board.marker_corners()
    return cv2.aruco.Board([corners[index[i]].astype(np.float32) for i in marker_ids], dictionary,
                           np.arange(len(marker_ids)))


def _near_prediction(pixels: np.ndarray, predicted: np.ndarray, fraction: float) -> bool:
    """Whether every corner of `pixels` (4, 2) lies within `fraction` of the predicted marker's side
    of its predicted corner, along each of the marker's two side directions in the image.

    Measured along the marker's own sides, not as a distance, so that a marker seen obliquely,
    whose neighbour across its short sides is close in the image, still keeps that neighbour
    1.1 sides away.
    """
    across = 0.5 * (predicted[1] - predicted[0] + predicted[2] - predicted[3])  # along the top and bottom sides
    down = 0.5 * (predicted[3] - predicted[0] + predicted[2] - predicted[1])  # along the left and right sides
    in_sides = np.linalg.solve(np.stack([across, down], axis=1), (pixels - predicted).T)  # (2, 4), side lengths
    return bool(np.all(np.abs(in_sides) <= fraction))


def _sides(corners: np.ndarray) -> np.ndarray:
    """Side lengths (..., 4) of quads (..., 4, 2), side k from corner k to corner k + 1."""
    return np.linalg.norm(corners - corners[..., [1, 2, 3, 0], :], axis=-1)


def _inward(corners: np.ndarray) -> np.ndarray:
    """(4, 2) unit vectors from each corner towards the quad's centre."""
    towards = corners.mean(axis=0) - corners
    return towards / np.linalg.norm(towards, axis=1, keepdims=True)

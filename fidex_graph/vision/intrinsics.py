"""Camera intrinsics from views of a ChArUco board: detect, screen, calibrate, choose a model.

Each usable view is the board's chessboard corners found in one image with their ids. Views
that are blurred (edges wider than `max_blur_px`) or that repeat an earlier view (corners
moved less than `min_shift_px`) are set aside. OpenCV's calibrateCamera is run with the
standard model (k1, k2, p1, p2, k3) and the rational one (k1..k6, p1, p2); the model kept is
the one with the lower held-out error: calibrated on all but a fold of views, each left-out
view's board pose fitted with those intrinsics, its corners' reprojection RMS taken. The
rational model, with three more parameters, must beat the standard one by RATIONAL_MARGIN.
Pixels follow OpenCV (pixel (0, 0) is centred at coordinate (0, 0)).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.charuco import CharucoSpec

MODELS = {"standard": 0, "rational": cv2.CALIB_RATIONAL_MODEL}
RATIONAL_MARGIN = 0.02  # the rational model must lower the held-out error by 2 % to be chosen
MIN_CORNERS = 8  # corners a view needs (non-collinear) to constrain a board pose and help the fit
MIN_VIEWS = 6
FOLDS = 5
COVERAGE_GRID = (6, 4)  # cells across and down the image for the coverage check
MIN_COVERAGE = 0.75  # share of cells that should hold a corner
CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)


class CalibrationError(ValueError):
    """Too few usable views, or the calibration failed: one line for the user."""


@dataclass(frozen=True)
class View:
    name: str  # where it came from: a file name or a video frame
    ids: np.ndarray = field(repr=False)  # (N,) ChArUco corner ids
    image_points: np.ndarray = field(repr=False)  # (N, 2) float32 px, as detected (distorted)
    object_points: np.ndarray = field(repr=False)  # (N, 3) float32 board coordinates (m)
    blur_px: float  # edge spread: the sigma of a Gaussian blur with the same steepest edges (px)


@dataclass(frozen=True)
class Screened:
    kept: list[View]
    blurred: list[View]
    duplicates: list[View]
    unusable: list[str]  # names of images where the board was not found well enough


def board_detector(charuco: CharucoSpec) -> cv2.aruco.CharucoDetector:
    return cv2.aruco.CharucoDetector(charuco.board())


def edge_blur_px(grey: np.ndarray, points: np.ndarray) -> float:
    """How blurred the board's edges are, as the sigma (px) of a Gaussian blur whose steepest
    slope matches theirs: a step of contrast C blurred by sigma rises at most C / (sigma sqrt(2 pi)).

    Measured inside the corners' bounding box: contrast between the 5th and 95th percentile
    levels, slope the 99.5th percentile of the gradient magnitude (Scharr, so a unit ramp reads
    one level per pixel). A sharp render reads ~0.6 px.
    """
    x0, y0 = np.floor(points.min(axis=0)).astype(int)
    x1, y1 = np.ceil(points.max(axis=0)).astype(int) + 1
    patch = grey[max(y0, 0):y1, max(x0, 0):x1].astype(np.float32)
    if patch.shape[0] < 8 or patch.shape[1] < 8:
        return float("inf")
    low, high = np.percentile(patch, (5, 95))
    gx = cv2.Scharr(patch, cv2.CV_32F, 1, 0) / 32.0
    gy = cv2.Scharr(patch, cv2.CV_32F, 0, 1) / 32.0
    slope = np.percentile(np.hypot(gx, gy), 99.5)
    return float((high - low) / (np.sqrt(2 * np.pi) * slope)) if slope > 0 else float("inf")


def detect_view(grey: np.ndarray, name: str, charuco: CharucoSpec,
                detector: cv2.aruco.CharucoDetector) -> View | None:
    """The board's corners in one grey image, or None when fewer than MIN_CORNERS non-collinear ones are found."""
    corners, ids, _, _ = detector.detectBoard(grey)
    if ids is None or len(ids) < MIN_CORNERS:
        return None
    object_points, image_points = charuco.board().matchImagePoints(corners, ids)
    object_points, image_points = object_points.reshape(-1, 3), image_points.reshape(-1, 2)
    centred = object_points[:, :2] - object_points[:, :2].mean(axis=0)
    if np.linalg.svd(centred, compute_uv=False)[-1] < 0.5 * charuco.square_length:  # all on one line
        return None
    return View(name, ids.ravel(), image_points.astype(np.float32), object_points.astype(np.float32),
                edge_blur_px(grey, image_points))


def is_repeat(view: View, earlier: View, min_shift_px: float) -> bool:
    """Whether `view` shows the board where `earlier` did: the corners both saw moved less than
    `min_shift_px` (median), and they saw mostly the same corners."""
    common, here, there = np.intersect1d(view.ids, earlier.ids, return_indices=True)
    if len(common) < 0.8 * min(len(view.ids), len(earlier.ids)):
        return False
    shift = np.linalg.norm(view.image_points[here] - earlier.image_points[there], axis=1)
    return bool(np.median(shift) < min_shift_px)


def screen_views(views: list[View | str], max_blur_px: float, min_shift_px: float) -> Screened:
    """Split views into those kept, blurred ones and repeats (of a kept view); a name in place of
    a view is an image where the board was not found."""
    kept, blurred, duplicates, unusable = [], [], [], []
    for view in views:
        if isinstance(view, str):
            unusable.append(view)
        elif view.blur_px > max_blur_px:
            blurred.append(view)
        elif any(is_repeat(view, other, min_shift_px) for other in kept):
            duplicates.append(view)
        else:
            kept.append(view)
    return Screened(kept, blurred, duplicates, unusable)


@dataclass(frozen=True)
class Calibration:
    camera: CameraIntrinsics
    model: str  # a key of MODELS
    rms_px: float  # reprojection RMS over every corner of the kept views, fitted on all of them
    per_view_rms_px: dict[str, float]  # view name -> its corners' RMS
    heldout_rms_px: dict[str, float]  # model -> held-out reprojection RMS


def _fit(views: list[View], size: tuple[int, int], model: str):
    rms, matrix, distortion, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        [v.object_points for v in views], [v.image_points for v in views], size, None, None,
        flags=MODELS[model], criteria=CRITERIA)
    return rms, matrix, distortion.ravel(), per_view.ravel()


def heldout_rms(views: list[View], size: tuple[int, int], model: str, folds: int = FOLDS) -> float:
    """Reprojection RMS (px) of views left out of the calibration, over `folds` folds."""
    squared, count = 0.0, 0
    for fold in range(folds):
        test = views[fold::folds]
        train = [v for k, v in enumerate(views) if k % folds != fold]
        _, matrix, distortion, _ = _fit(train, size, model)
        for view in test:
            ok, rvec, tvec = cv2.solvePnP(view.object_points, view.image_points, matrix, distortion)
            if not ok:
                return float("inf")
            rvec, tvec = cv2.solvePnPRefineLM(view.object_points, view.image_points, matrix, distortion, rvec, tvec)
            projected, _ = cv2.projectPoints(view.object_points, rvec, tvec, matrix, distortion)
            squared += float(np.sum((projected.reshape(-1, 2) - view.image_points) ** 2))
            count += len(view.ids)
    return float(np.sqrt(squared / count))


def calibrate(views: list[View], size: tuple[int, int], models: tuple[str, ...] = tuple(MODELS)) -> Calibration:
    """Intrinsics from the kept views at image `size` (width, height), the model chosen by held-out error."""
    if len(views) < MIN_VIEWS:
        raise CalibrationError(f"{len(views)} usable views; at least {MIN_VIEWS} are needed (20 or more is good)")
    heldout = {model: heldout_rms(views, size, model) for model in models}
    model = min(heldout, key=heldout.get)
    if model == "rational" and "standard" in heldout and heldout["rational"] > (1 - RATIONAL_MARGIN) * heldout["standard"]:
        model = "standard"
    rms, matrix, distortion, per_view = _fit(views, size, model)
    camera = CameraIntrinsics(matrix, distortion, size[0], size[1])
    return Calibration(camera, model, float(rms), {v.name: float(e) for v, e in zip(views, per_view)}, heldout)


@dataclass(frozen=True)
class Coverage:
    cells: np.ndarray  # (rows, cols) corners seen per cell of COVERAGE_GRID
    empty_corners: list[str]  # image corners ("top-left", ...) whose cell holds no corner

    @property
    def share(self) -> float:
        return float(np.mean(self.cells > 0))

    @property
    def poor(self) -> bool:
        return self.share < MIN_COVERAGE or bool(self.empty_corners)


def coverage(views: list[View], size: tuple[int, int], grid: tuple[int, int] = COVERAGE_GRID) -> Coverage:
    """How the kept views' corners spread over the image."""
    cols, rows = grid
    cells = np.zeros((rows, cols), int)
    for view in views:
        c = np.clip((view.image_points[:, 0] / size[0] * cols).astype(int), 0, cols - 1)
        r = np.clip((view.image_points[:, 1] / size[1] * rows).astype(int), 0, rows - 1)
        np.add.at(cells, (r, c), 1)
    named = {"top-left": (0, 0), "top-right": (0, cols - 1), "bottom-left": (rows - 1, 0),
             "bottom-right": (rows - 1, cols - 1)}
    return Coverage(cells, [name for name, (r, c) in named.items() if cells[r, c] == 0])


def coverage_picture(views: list[View], size: tuple[int, int], cover: Coverage) -> np.ndarray:
    """A BGR picture of the image area: every kept corner as a dot coloured by view, cells without
    corners shaded red, the grid drawn."""
    width, height = size
    picture = np.full((height, width, 3), 235, np.uint8)
    rows, cols = cover.cells.shape
    for r in range(rows):
        for c in range(cols):
            x0, x1 = c * width // cols, (c + 1) * width // cols
            y0, y1 = r * height // rows, (r + 1) * height // rows
            if cover.cells[r, c] == 0:
                picture[y0:y1, x0:x1] = (190, 190, 250)
            cv2.rectangle(picture, (x0, y0), (x1 - 1, y1 - 1), (160, 160, 160), 1)
    for k, view in enumerate(views):
        hue = int(180 * k / max(len(views), 1))
        colour = cv2.cvtColor(np.uint8([[[hue, 220, 200]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
        for x, y in view.image_points:
            cv2.circle(picture, (int(round(x)), int(round(y))), 3, colour, -1, cv2.LINE_AA)
    text = f"{len(views)} views, corners in {cover.share:.0%} of the cells"
    cv2.putText(picture, text, (12, height - 14), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (40, 40, 40), 2, cv2.LINE_AA)
    return picture


def camera_info_yaml(camera: CameraIntrinsics, model: str, name: str = "camera") -> str:
    """ROS sensor_msgs/CameraInfo as camera_calibration_parsers writes it: plumb_bob for the
    standard model, rational_polynomial for the rational one; the projection matrix is the new
    camera matrix of the undistorted image with every pixel valid (alpha 0), as ROS's own
    calibrator sets it."""
    size = (camera.width, camera.height)
    projection, _ = cv2.getOptimalNewCameraMatrix(camera.camera_matrix, camera.distortion, size, 0.0)
    coefficients = np.asarray(camera.distortion, float).ravel()
    coefficients = coefficients[:8] if model == "rational" else coefficients[:5]

    def matrix(rows: int, cols: int, values) -> str:
        data = ", ".join(f"{v:.10g}" for v in np.asarray(values, float).ravel())
        return f"\n  rows: {rows}\n  cols: {cols}\n  data: [{data}]"

    return (f"image_width: {camera.width}\nimage_height: {camera.height}\ncamera_name: {name}\n"
            f"camera_matrix:{matrix(3, 3, camera.camera_matrix)}\n"
            f"distortion_model: {'rational_polynomial' if model == 'rational' else 'plumb_bob'}\n"
            f"distortion_coefficients:{matrix(1, len(coefficients), coefficients)}\n"
            f"rectification_matrix:{matrix(3, 3, np.eye(3))}\n"
            f"projection_matrix:{matrix(3, 4, np.hstack([projection, np.zeros((3, 1))]))}\n")

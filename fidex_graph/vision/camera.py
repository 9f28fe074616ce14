"""Pinhole camera intrinsics, read from and written to OpenCV calibration YAML.

The YAML holds `camera_matrix` (3x3), `distortion_coefficients` (OpenCV order), `image_width`
and `image_height`, as OpenCV's calibration samples write them. Detected corners are
undistorted once on the way in, so the estimator works with an ideal pinhole model;
`project` goes the other way, for predictions of where something appears in the image.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from fidex_graph.vision.projection import project


MAX_IMAGE_SIDE_PX = 65535  # larger than any camera; bounds what a camera file may claim


class CameraError(ValueError):
    """The camera file is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class CameraIntrinsics:
    camera_matrix: np.ndarray = field(repr=False)  # 3x3 K (px)
    distortion: np.ndarray = field(repr=False)  # OpenCV distortion coefficients, possibly empty
    width: int  # image width (px)
    height: int  # image height (px)

    def __post_init__(self):
        k = np.asarray(self.camera_matrix, float)
        if k.shape != (3, 3) or k[0, 0] <= 0 or k[1, 1] <= 0 or not np.all(np.isfinite(k)):
            raise CameraError("camera_matrix must be a finite 3x3 matrix with positive focal lengths")
        if self.width <= 0 or self.height <= 0:
            raise CameraError("image_width and image_height must be positive")

    @classmethod
    def pinhole(cls, focal_px: float, width: int, height: int) -> "CameraIntrinsics":
        """Square pixels, principal point at the image centre, no distortion."""
        k = np.array([[focal_px, 0, (width - 1) / 2], [0, focal_px, (height - 1) / 2], [0, 0, 1.0]])
        return cls(k, np.zeros(0), width, height)

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.distortion != 0))

    def project(self, camera_p: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) in this camera's image, distortion included, of camera-frame points (N, 3, m)
        in front of it."""
        camera_p = np.asarray(camera_p, float)
        if not self.has_distortion or len(camera_p) == 0:
            return project(self.camera_matrix, camera_p)
        pixels, _ = cv2.projectPoints(camera_p.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self.camera_matrix,
                                      self.distortion)
        return pixels.reshape(-1, 2)

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) as an ideal pinhole camera with the same K would have seen them."""
        if not self.has_distortion or len(pixels) == 0:
            return np.asarray(pixels, float)
        out = cv2.undistortPoints(np.asarray(pixels, float).reshape(-1, 1, 2), self.camera_matrix,
                                  self.distortion, P=self.camera_matrix)
        return out.reshape(-1, 2)

    def distort(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) of an ideal pinhole camera with the same K where this lens puts them: the
        inverse of `undistort`, for drawing on the image as it was taken."""
        if not self.has_distortion or len(pixels) == 0:
            return np.asarray(pixels, float)
        rays = np.linalg.solve(self.camera_matrix, np.column_stack([pixels, np.ones(len(pixels))]).T).T
        out, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), self.camera_matrix, self.distortion)
        return out.reshape(-1, 2)


def load_camera_yaml(path: Path) -> CameraIntrinsics:
    """Intrinsics from an OpenCV calibration YAML; CameraError naming the file for anything else."""
    path = Path(path)
    if not path.is_file():
        raise CameraError(f"{path}: no such camera file")
    try:
        # A YAML syntax error reaches Python as SystemError (OpenCV raises inside the constructor).
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as err:
        raise CameraError(f"{path}: not an OpenCV YAML file ({_first_line(err)})") from None
    try:
        if not storage.isOpened():
            raise CameraError(f"{path}: not an OpenCV YAML file")
        matrix = _matrix(storage, "camera_matrix", path)
        if matrix is None:
            raise CameraError(f"{path}: no camera_matrix")
        distortion = _matrix(storage, "distortion_coefficients", path)
        width = _size(storage, "image_width", path)
        height = _size(storage, "image_height", path)
    finally:
        storage.release()
    distortion = np.zeros(0) if distortion is None else distortion.reshape(-1).astype(float)
    try:
        return CameraIntrinsics(matrix.astype(float), distortion, width, height)
    except CameraError as err:
        raise CameraError(f"{path}: {err}") from None


def _matrix(storage: cv2.FileStorage, name: str, path: Path) -> np.ndarray | None:
    """An !!opencv-matrix node read field by field, or None when absent; CameraError when malformed.

    Not FileNode.mat(): OpenCV 5.1 corrupts its heap (abort, "double free") on a matrix node
    without `cols`, found by fuzzing (docs/reliability.md).
    """
    try:
        node = storage.getNode(name)  # asserts when the document's root is not a map
        if node.empty() or node.isNone():
            return None
        if not node.isMap():
            raise CameraError(f"{path}: {name} is not an OpenCV matrix (!!opencv-matrix with rows, cols, dt, data)")
        rows, cols, dt, data = (node.getNode(key) for key in ("rows", "cols", "dt", "data"))
        shape = [int(n.real()) if n.isInt() else -1 for n in (rows, cols)]
        if min(shape) < 1 or max(shape) > 64:
            raise CameraError(f"{path}: {name} needs whole rows and cols, 1..64")
        if not dt.isString() or dt.string().strip() not in ("d", "f", "i", "u", "s", "c", "w"):
            raise CameraError(f"{path}: {name} dt must name one channel of numbers (d, f, i, ...)")
        if not data.isSeq() or data.size() != shape[0] * shape[1]:
            raise CameraError(f"{path}: {name} needs rows x cols = {shape[0] * shape[1]} numbers in data")
        elements = [data.at(i) for i in range(data.size())]
        if not all(e.isInt() or e.isReal() for e in elements):
            raise CameraError(f"{path}: {name} data must hold numbers only")
        return np.array([e.real() for e in elements], float).reshape(shape)
    except (cv2.error, UnicodeDecodeError) as err:  # strings in the file need not be UTF-8
        raise CameraError(f"{path}: {name} is not an OpenCV matrix ({_first_line(err)})") from None


def _size(storage: cv2.FileStorage, name: str, path: Path) -> int:
    node = storage.getNode(name)  # the root is a map: _matrix read camera_matrix from it
    value = node.real() if node.isInt() or node.isReal() else None
    if value is None or not (np.isfinite(value) and value == int(value) and 0 < value <= MAX_IMAGE_SIDE_PX):
        raise CameraError(f"{path}: {name} must be a whole number of pixels, 1..{MAX_IMAGE_SIDE_PX}")
    return int(value)


def _first_line(err: Exception) -> str:
    """OpenCV's reason in one line, without its source location (a SystemError carries the cv2.error)."""
    cause = err.__cause__ if isinstance(err.__cause__, cv2.error) else err
    text = " ".join(str(cause).split())
    text = re.sub(r"^OpenCV\([^)]*\) \S+:\d+: error: \(-?\d+:([^)]*)\) ", r"\1: ", text)
    return text or type(err).__name__


def save_camera_yaml(path: Path, camera: CameraIntrinsics) -> None:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", camera.width)
    storage.write("image_height", camera.height)
    storage.write("camera_matrix", camera.camera_matrix)
    storage.write("distortion_coefficients", camera.distortion.reshape(1, -1) if camera.distortion.size
                  else np.zeros((1, 5)))
    storage.release()

"""Pinhole camera intrinsics, read from and written to OpenCV calibration YAML.

The YAML holds `camera_matrix` (3x3), `distortion_coefficients` (OpenCV order), `image_width`
and `image_height`, as OpenCV's calibration samples write them. Detected corners are
undistorted once on the way in, so the estimator works with an ideal pinhole model.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np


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

    def undistort(self, pixels: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) as an ideal pinhole camera with the same K would have seen them."""
        if not self.has_distortion or len(pixels) == 0:
            return np.asarray(pixels, float)
        out = cv2.undistortPoints(np.asarray(pixels, float).reshape(-1, 1, 2), self.camera_matrix,
                                  self.distortion, P=self.camera_matrix)
        return out.reshape(-1, 2)

    def with_size(self, width: int, height: int) -> "CameraIntrinsics":
        return CameraIntrinsics(self.camera_matrix, self.distortion, width, height)


def load_camera_yaml(path: Path) -> CameraIntrinsics:
    path = Path(path)
    if not path.is_file():
        raise CameraError(f"{path}: no such camera file")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as err:
        raise CameraError(f"{path}: not an OpenCV YAML file ({err.err})") from None
    try:
        if not storage.isOpened():
            raise CameraError(f"{path}: not an OpenCV YAML file")
        matrix = storage.getNode("camera_matrix").mat()
        distortion = storage.getNode("distortion_coefficients").mat()
        width = storage.getNode("image_width").real()
        height = storage.getNode("image_height").real()
    finally:
        storage.release()
    if matrix is None:
        raise CameraError(f"{path}: no camera_matrix")
    if not width or not height:
        raise CameraError(f"{path}: no image_width/image_height")
    distortion = np.zeros(0) if distortion is None else distortion.reshape(-1).astype(float)
    try:
        return CameraIntrinsics(matrix.astype(float), distortion, int(width), int(height))
    except CameraError as err:
        raise CameraError(f"{path}: {err}") from None


def save_camera_yaml(path: Path, camera: CameraIntrinsics) -> None:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("image_width", camera.width)
    storage.write("image_height", camera.height)
    storage.write("camera_matrix", camera.camera_matrix)
    storage.write("distortion_coefficients", camera.distortion.reshape(1, -1) if camera.distortion.size
                  else np.zeros((1, 5)))
    storage.release()

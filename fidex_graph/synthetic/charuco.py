"""Synthetic captures for camera calibration: a ChArUco board, or any ideal-pinhole render, seen
through a lens with known distortion.

An image through a distorting lens is rendered in two steps: an ideal pinhole image with the
same focal length on a larger canvas (distortion can pull pixels in from outside the frame),
then resampled at every output pixel from where the lens maps it (cv2.undistortPoints gives
each distorted pixel's ideal position). The board is drawn from OpenCV's own image of it at a
whole number of texels per marker module, warped at `supersample` times the resolution and
averaged down, so its edges land where its geometry puts them.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.charuco import CharucoSpec
from fidex_graph.model.transforms import axis_angle_to_matrix, make_transform

MIN_TEXELS_PER_MODULE = 12


@dataclass(frozen=True)
class LensCanvas:
    """The ideal pinhole canvas a distorted camera's images are rendered from."""

    camera: CameraIntrinsics  # the distorted camera
    ideal: CameraIntrinsics  # same focal length, principal point moved in by the padding, no distortion
    map_x: np.ndarray  # (height, width) float32: ideal-canvas x of each distorted pixel
    map_y: np.ndarray


def lens_canvas(camera: CameraIntrinsics) -> LensCanvas:
    """The padded ideal canvas covering every ray the distorted camera's pixels see."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    pixels = np.stack([u, v], -1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(pixels, camera.camera_matrix, camera.distortion, P=camera.camera_matrix).reshape(
        camera.height, camera.width, 2)
    pad_x = int(np.ceil(max(-ideal[..., 0].min(), ideal[..., 0].max() - camera.width + 1, 0))) + 2
    pad_y = int(np.ceil(max(-ideal[..., 1].min(), ideal[..., 1].max() - camera.height + 1, 0))) + 2
    k = camera.camera_matrix.copy()
    k[0, 2] += pad_x
    k[1, 2] += pad_y
    canvas = CameraIntrinsics(k, np.zeros(0), camera.width + 2 * pad_x, camera.height + 2 * pad_y)
    return LensCanvas(camera, canvas, (ideal[..., 0] + pad_x).astype(np.float32), (ideal[..., 1] + pad_y).astype(np.float32))


def through_lens(canvas: LensCanvas, ideal_image: np.ndarray) -> np.ndarray:
    """The distorted camera's image of what `ideal_image` (rendered with canvas.ideal) shows."""
    return cv2.remap(ideal_image, canvas.map_x, canvas.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def board_texture(charuco: CharucoSpec) -> tuple[np.ndarray, float]:
    """OpenCV's image of the board, and its texel side (m): the fewest texels, at least
    MIN_TEXELS_PER_MODULE a marker module, for which squares, markers and the margins between
    them are all whole numbers of texels."""
    modules = charuco.dictionary.markerSize + 2
    ratio = charuco.marker_length / charuco.square_length
    for square_px in range(modules, 4096):
        marker_px = square_px * ratio
        if (abs(marker_px - round(marker_px)) < 1e-6 and round(marker_px) % modules == 0
                and round(marker_px) // modules >= MIN_TEXELS_PER_MODULE and (square_px - round(marker_px)) % 2 == 0):
            break
    else:
        raise ValueError("no texel size fits this board's squares and markers exactly")
    image = charuco.board().generateImage((charuco.squares_x * square_px, charuco.squares_y * square_px),
                                          marginSize=0, borderBits=1)
    return image, charuco.square_length / square_px


def render_board_view(charuco: CharucoSpec, texture: tuple[np.ndarray, float], camera_T_board: np.ndarray,
                      canvas: LensCanvas, rng: np.random.Generator, *, blur_sigma_px: float = 0.6,
                      noise_std: float = 2.0, supersample: int = 3) -> np.ndarray:
    """A grey uint8 image of the board (OpenCV board coordinates, m) through the distorted camera."""
    image, texel = texture
    ideal = canvas.ideal
    scale = np.diag([supersample, supersample, 1.0])
    scale[:2, 2] = (supersample - 1) / 2  # hi-res pixel centres
    board_H_texture = np.array([[texel, 0, texel / 2], [0, texel, texel / 2], [0, 0, 1.0]])
    hires_H_texture = scale @ ideal.camera_matrix @ camera_T_board[:3, [0, 1, 3]] @ board_H_texture
    size = (ideal.width * supersample, ideal.height * supersample)
    paper = rng.uniform(170, 240)
    ink = rng.uniform(10, 45)
    levels = (ink + (paper - ink) * (image.astype(np.float32) / 255.0))
    background = np.float32(rng.uniform(60, 140))
    hires = cv2.warpPerspective(levels, hires_H_texture, size, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=float(background))
    low = cv2.resize(hires, (ideal.width, ideal.height), interpolation=cv2.INTER_AREA)
    out = through_lens(canvas, low)
    if blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), blur_sigma_px)
    out = out + rng.normal(0, noise_std, out.shape)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def sample_board_pose(charuco: CharucoSpec, camera: CameraIntrinsics, rng: np.random.Generator, *,
                      distance_m: tuple[float, float] = (0.35, 0.65), tilt_deg: float = 40.0,
                      centre_px: np.ndarray | None = None) -> np.ndarray:
    """camera_T_board: the board's centre on the ray through a pixel (uniform over the image
    unless given), at a distance in `distance_m`, turned towards the camera then tilted by up
    to `tilt_deg` about two axes and rolled up to 30 degrees."""
    if centre_px is None:
        centre_px = rng.uniform((0, 0), (camera.width, camera.height))
    ray = np.linalg.solve(camera.camera_matrix, np.array([*centre_px, 1.0]))
    ray /= np.linalg.norm(ray)
    facing = np.eye(3)  # board z (into the paper) along the camera's z: the camera sees the front
    for axis, limit in ((np.array([1.0, 0, 0]), tilt_deg), (np.array([0, 1.0, 0]), tilt_deg),
                        (np.array([0, 0, 1.0]), 30.0)):
        facing = facing @ axis_angle_to_matrix(axis, np.radians(rng.uniform(-limit, limit)))
    centre = np.array([charuco.width / 2, charuco.height / 2, 0.0])
    return make_transform(facing, rng.uniform(*distance_m) * ray - facing @ centre)

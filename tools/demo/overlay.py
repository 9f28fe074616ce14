"""Pictures of the demo: the arm's image with the target and the estimate drawn over it, tiled."""

from __future__ import annotations

import cv2
import numpy as np

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.projection import project
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert, transform_points

TARGET_BGR = (60, 220, 60)  # green: where the arm was asked to go
ESTIMATE_BGR = (230, 60, 230)  # magenta: where fidex sees it
TILE_WIDTH_PX = 480


def skeleton_pixels(robot: Robot, angles: np.ndarray, base_T_camera: np.ndarray,
                    camera: CameraIntrinsics) -> np.ndarray:
    """(N, 2) px: every body's origin from the root out, then the end-effector point."""
    poses = robot.model.link_poses(np.asarray(angles, float))
    base_p = [poses[link][:3, 3] for link in robot.model.links if robot.model.body_of(link) == link]
    base_p.append(robot.base_p_end_effector(angles))
    camera_p = transform_points(invert(base_T_camera), np.array(base_p))
    return project(camera.camera_matrix, camera_p)


def draw_skeleton(image: np.ndarray, pixels: np.ndarray, bgr: tuple[int, int, int]) -> None:
    points = [tuple(int(round(c)) for c in p) for p in pixels]
    for a, b in zip(points, points[1:]):
        cv2.line(image, a, b, bgr, 3, cv2.LINE_AA)
    for p in points:
        cv2.circle(image, p, 5, bgr, -1, cv2.LINE_AA)


def crop_around(image: np.ndarray, pixels: np.ndarray, margin: float = 0.6) -> np.ndarray:
    """The part of `image` around `pixels` (N, 2), `margin` of their extent added on every side,
    widened to the image's aspect ratio and kept inside it."""
    height, width = image.shape[:2]
    (u0, v0), (u1, v1) = pixels.min(axis=0), pixels.max(axis=0)
    half_w, half_h = (u1 - u0) * (0.5 + margin), (v1 - v0) * (0.5 + margin)
    half_w = min(max(half_w, half_h * width / height, 32), width / 2)
    half_h = min(half_w * height / width, height / 2)
    cu = min(max((u0 + u1) / 2, half_w), width - half_w)
    cv = min(max((v0 + v1) / 2, half_h), height - half_h)
    return image[int(cv - half_h):int(cv + half_h), int(cu - half_w):int(cu + half_w)]


def overlay(image: np.ndarray, robot: Robot, camera: CameraIntrinsics, base_T_camera: np.ndarray,
            target: np.ndarray, estimate: np.ndarray | None, caption: str) -> np.ndarray:
    """`image` (BGR) around the arm, with the target's skeleton (green) and the estimate's
    (magenta), both drawn through `base_T_camera`, and `caption` along the top."""
    out = image.copy()
    target_px = skeleton_pixels(robot, target, base_T_camera, camera)
    draw_skeleton(out, target_px, TARGET_BGR)
    if estimate is not None:
        draw_skeleton(out, skeleton_pixels(robot, estimate, base_T_camera, camera), ESTIMATE_BGR)
    out = np.ascontiguousarray(crop_around(out, target_px))
    scale = out.shape[1] / TILE_WIDTH_PX  # the caption reads the same once tiled
    cv2.rectangle(out, (0, 0), (out.shape[1], int(24 * scale)), (0, 0, 0), -1)
    cv2.putText(out, caption, (int(6 * scale), int(17 * scale)), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale,
                (255, 255, 255), max(1, round(scale)), cv2.LINE_AA)
    return out


def tile_strip(rows: list[list[np.ndarray]]) -> np.ndarray:
    """Images in a grid (one list per row, rows padded with black), each scaled to TILE_WIDTH_PX."""
    tiles = [[cv2.resize(im, (TILE_WIDTH_PX, round(im.shape[0] * TILE_WIDTH_PX / im.shape[1])),
                         interpolation=cv2.INTER_AREA) for im in row] for row in rows]
    height = max(t.shape[0] for row in tiles for t in row)
    columns = max(len(row) for row in tiles)
    blank = np.zeros((height, TILE_WIDTH_PX, 3), np.uint8)
    padded = [[np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0))) for t in row] + [blank] * (columns - len(row))
              for row in tiles]
    return np.vstack([np.hstack(row) for row in padded])

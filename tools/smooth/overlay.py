"""The overlay video of `fidex smooth --overlay`: each frame with the smoothed state drawn over it.

Drawn through the estimated camera: each link's outline (the silhouette of its mesh's convex
hull), the board outlines, and the skeleton. A frame the motion model carried (no board seen)
says so in red; the status and the frame's time are written along the top.
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import cv2
import numpy as np
import trimesh
import yourdfpy

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.solve.estimator import FrameEstimate
from fidex_graph.model.meshes import resolve_mesh_filename
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert, transform_points

LINK_BGR = (230, 60, 230)  # magenta: where fidex sees each link
BOARD_BGR = (60, 220, 60)  # green: the board outlines
PREDICTED_BGR = (40, 40, 230)


def link_hulls(robot: Robot) -> dict[str, np.ndarray]:
    """Each link's mesh convex-hull vertices (K, 3) in its link frame (m), from the URDF's visuals."""
    urdf_path = sorted(Path(robot.folder).glob("*.urdf"))[0]
    urdf = yourdfpy.URDF.load(str(urdf_path), build_scene_graph=False, load_meshes=False)
    out = {}
    for link in urdf.robot.links:
        points = []
        for visual in link.visuals:
            element = visual.geometry.mesh
            if element is None:
                continue
            mesh = trimesh.load(str(resolve_mesh_filename(element.filename, urdf_path.parent)), force="mesh")
            if element.scale is not None:
                mesh.apply_scale(element.scale)
            if visual.origin is not None:
                mesh.apply_transform(np.asarray(visual.origin, float))
            points.append(mesh.convex_hull.vertices)
        if points:
            out[link.name] = trimesh.PointCloud(np.vstack(points)).convex_hull.vertices
    return out


class OverlayWriter:
    """An H.264 MP4 of frames with their estimates drawn over them."""

    def __init__(self, path: Path, robot: Robot, size: tuple[int, int], fps: float):
        import av  # only `--overlay` needs PyAV's encoder

        self.robot = robot
        self.hulls = link_hulls(robot)
        self._container = av.open(str(path), "w")
        self._stream = self._container.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        self._stream.codec_context.width, self._stream.codec_context.height = size
        self._stream.codec_context.pix_fmt = "yuv420p"
        self._stream.options = {"crf": "23", "preset": "veryfast"}
        self._av = av

    def write(self, image: np.ndarray, estimate: FrameEstimate, camera: CameraIntrinsics, caption: str) -> None:
        out = image.copy()
        if estimate.joints and estimate.base_T_camera is not None:
            self._draw(out, estimate, camera)
        colour = PREDICTED_BGR if estimate.predicted else (255, 255, 255)
        text = caption + ("  PREDICTED (no board seen)" if estimate.predicted else "")
        cv2.rectangle(out, (0, 0), (out.shape[1], 28), (0, 0, 0), -1)
        cv2.putText(out, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 1, cv2.LINE_AA)
        frame = self._av.VideoFrame.from_ndarray(out, format="bgr24")
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def _draw(self, image: np.ndarray, estimate: FrameEstimate, camera: CameraIntrinsics) -> None:
        model = self.robot.model
        angles = np.array([estimate.joints[n] for n in model.joint_names])
        camera_T_base = invert(estimate.base_T_camera)
        poses = model.link_poses(angles)
        for link, hull in self.hulls.items():
            pixels = _pixels(camera, transform_points(camera_T_base @ poses[link], hull))
            if pixels is not None:
                cv2.polylines(image, [cv2.convexHull(pixels)], True, LINK_BGR, 2, cv2.LINE_AA)
        for board in self.robot.spec.boards:
            corners = transform_points(camera_T_base @ poses[board.link] @ board.link_T_board, board.outline_corners())
            pixels = _pixels(camera, corners)
            if pixels is not None:
                cv2.polylines(image, [pixels], True, BOARD_BGR, 2, cv2.LINE_AA)
        origins = np.array([poses[link][:3, 3] for link in model.links])
        skeleton = _pixels(camera, transform_points(camera_T_base, origins))
        if skeleton is not None:
            cv2.polylines(image, [skeleton], False, LINK_BGR, 1, cv2.LINE_AA)

    def close(self) -> None:
        for packet in self._stream.encode():
            self._container.mux(packet)
        self._container.close()


def _pixels(camera: CameraIntrinsics, camera_p: np.ndarray) -> np.ndarray | None:
    """Integer pixels (N, 1, 2) of camera-frame points through the lens, None when any is behind the camera."""
    if np.any(camera_p[:, 2] <= 0.01):
        return None
    return np.round(camera.project(camera_p)).astype(np.int32).reshape(-1, 1, 2)

"""A Rerun view of the estimates: what the camera saw, where the robot and the camera are, and how
each joint's estimate, reading and offset move from frame to frame.

    with RerunView(robot, "run.rrd", camera) as view:       # or "HOST:PORT", a rerun+http:// URL, or
        result = pipeline.process(image, readings)          #   None to spawn a viewer
        view.log_frame(index, image, result.observations, result.estimate, readings)

Needs rerun-sdk (`pip install 'fidex[viz]'`); 0.24 to 0.46 are known to work. Entities, in the
robot's base frame (metres; "world" is z up as the URDF is):

    world/robot/<link>             Transform3D base_T_link at the estimated angles (the link's mesh,
                                   from the URDF, and its boards' outlines below it, both static)
    world/camera                   Transform3D base_T_camera
    world/camera/image             Pinhole (the frustum; K as the estimate used it) and the image (JPEG)
    world/camera/image/markers     LineStrips2D: each detected marker's outline, labelled with its id
                                   (green; red where the estimator rejected it as an outlier)
    world/camera/image/detected    Points2D: corners the detector found, where they are in the image
    world/camera/image/reprojected Points2D: the same corners predicted by the estimate
    world/camera/image/rejected    Points2D: corners of the rejected markers
    joints/<joint>/estimate|plus_sigma|minus_sigma|reading      degrees (sigma lines only for
    offsets/<joint>/estimate|plus_sigma|minus_sigma             joints the image observed)
    status                         TextLog: ok, degraded or failed, with the reasons
    residual_rms_px, markers       Scalars

Timelines: `frame` (the caller's frame index) and, when a stamp is given, `time` (seconds on the
source's clock). A failed frame logs its image, detections and status only, so the 3D view keeps
the last estimate until the next one; the status says so.
"""

from __future__ import annotations

import logging
import socket
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.solve.estimator import DEGRADED, FAILED, OK, FrameEstimate
from fidex_graph.vision.projection import project
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert, transform_points

log = logging.getLogger(__name__)

DEFAULT_VIEWER_PORT = 9876  # where `rerun` listens unless told otherwise
JPEG_QUALITY = 90
FRUSTUM_DEPTH_M = 0.08  # how far from the camera the image plane is drawn in 3D
DETECTED_RGB, REPROJECTED_RGB, REJECTED_RGB = (40, 220, 40), (230, 40, 230), (250, 60, 30)
ESTIMATE_RGB, SIGMA_RGB, READING_RGB, OFFSET_RGB = (60, 120, 230), (160, 190, 240), (240, 150, 30), (40, 170, 90)
MESH_RGB, BOARD_RGB, OBJECT_RGB = (200, 200, 205), (20, 20, 20), (230, 180, 60)
STATUS_LEVELS = {OK: "INFO", DEGRADED: "WARN", FAILED: "ERROR"}


SPAWN_VIEWER = "spawn"  # what a bare `--rerun` stands for: spawn a viewer


class RerunUnavailable(RuntimeError):
    """rerun-sdk is not installed, or the viewer or file cannot be reached (one line)."""


def _rerun():
    try:
        import rerun
    except ModuleNotFoundError:
        raise RerunUnavailable("--rerun needs rerun-sdk, which is not installed: pip install 'fidex[viz]'") from None
    return rerun


def viewer_url(address: str) -> str:
    """A viewer's gRPC URL from HOST:PORT, :PORT or a URL as Rerun prints it (rerun+http://...)."""
    if "://" in address:
        return address
    host, _, port = address.rpartition(":")
    if not port.isdigit():
        raise RerunUnavailable(f"--rerun {address!r}: expected FILE.rrd, HOST:PORT or a rerun+http:// URL")
    return f"rerun+http://{host or '127.0.0.1'}:{port}/proxy"


def open_recording(target: str | None, application_id: str = "fidex"):
    """A Rerun RecordingStream writing to FILE.rrd, sending to a viewer at an address, or (None)
    spawning a viewer; RerunUnavailable saying why it cannot."""
    rr = _rerun()
    recording = rr.RecordingStream(application_id)
    if target is None:
        recording.spawn()
    elif target.endswith(".rrd"):
        path = Path(target)
        if not path.parent.is_dir():
            raise RerunUnavailable(f"--rerun {target}: no folder {path.parent}")
        recording.save(path)
    else:
        url = viewer_url(target)
        _check_listening(url)
        recording.connect_grpc(url)
    return recording


def check_viewer(address: str | None) -> None:
    """RerunUnavailable now if rerun-sdk is missing or (given an address) no viewer listens there."""
    _rerun()
    if address is not None:
        _check_listening(viewer_url(address))


def _check_listening(url: str) -> None:
    """Rerun buffers silently while no viewer answers: say so at once instead."""
    hostport = url.split("://", 1)[1].split("/", 1)[0]
    host, _, port = hostport.rpartition(":")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=2.0).close()
    except (OSError, ValueError):
        raise RerunUnavailable(f"no Rerun viewer at {hostport}: start one with `rerun`, or give --rerun FILE.rrd") \
            from None


def reprojected_corners(robot: Robot, estimate: FrameEstimate,
                        observations: Iterable[BoardObservation]) -> dict[int, np.ndarray]:
    """marker id -> (4, 2) ideal pinhole pixels of its corners predicted by the estimate (camera pose,
    joint angles, K), for every observed marker; empty when the estimate has no pose or joints."""
    if estimate.base_T_camera is None or not estimate.joints or estimate.camera_matrix is None:
        return {}
    angles = np.array([estimate.joints[name] for name in robot.model.joint_names])
    camera_T_base = invert(estimate.base_T_camera)
    base_T_links = robot.model.link_poses(angles)
    out = {}
    for observation in observations:
        camera_T_board = camera_T_base @ base_T_links[observation.board.link] @ observation.board.link_T_board
        pixels = project(estimate.camera_matrix, transform_points(camera_T_board, observation.board_p.reshape(-1, 3)))
        out.update(zip(observation.marker_ids, pixels.reshape(-1, 4, 2)))
    return out


class RerunView:
    """One robot's estimates in one Rerun recording: the static scene once, then `log_frame` per frame.

    `target` is FILE.rrd, a viewer address (HOST:PORT or a rerun+http:// URL), or None to spawn a
    viewer. `camera` gives the lens distortion for drawing corners on the image as it was taken
    (None: an ideal pinhole, as for an uncalibrated camera). Safe to call from one thread at a time.
    """

    def __init__(self, robot: Robot, target: str | None, camera: CameraIntrinsics | None = None,
                 recording=None, objects: Sequence[ObjectSpec] = ()):
        self._rr = _rerun()
        self.robot = robot
        self.camera = camera
        self.objects = tuple(objects)  # drawn where the estimates put them (fidex_graph.model.objects)
        self.recording = recording if recording is not None else open_recording(target)
        self._log_scene()
        self._log_object_shapes()

    def __enter__(self) -> "RerunView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Flush everything logged (a file is complete once this returns)."""
        self.recording.flush()
        disconnect = getattr(self.recording, "disconnect", None)
        if disconnect is not None:
            disconnect()

    def log_frame(self, frame: int, image: np.ndarray | None, observations: Iterable[BoardObservation],
                  estimate: FrameEstimate, readings: Mapping[str, float] | None = None,
                  stamp_s: float | None = None) -> None:
        """Everything about one frame: `image` (BGR or grey, as taken; None to leave it out), the board
        observations the estimate came from (FrameResult.observations), the estimate, and the
        encoder readings (rad) that went with the image."""
        rr, rec = self._rr, self.recording
        observations = list(observations)
        rec.set_time("frame", sequence=int(frame))
        if stamp_s is not None:
            rec.set_time("time", duration=float(stamp_s))
        if image is not None:
            ok, jpeg = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
            if ok:
                rec.log("world/camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        self._log_corners(observations, estimate)
        rec.log("status", rr.TextLog(_status_line(estimate), level=STATUS_LEVELS.get(estimate.status, "WARN")))
        rec.log("markers", rr.Scalars(float(sum(len(o.marker_ids) for o in observations))))
        if estimate.residual_rms_px is not None:
            rec.log("residual_rms_px", rr.Scalars(float(estimate.residual_rms_px)))
        if estimate.status != FAILED and estimate.base_T_camera is not None and estimate.joints:
            self._log_poses(estimate, image)
        self._log_series(estimate, readings)

    # ----------------------------------------------------------------- parts of a frame

    def _log_scene(self) -> None:
        rr, rec = self._rr, self.recording
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        from fidex_graph.model.meshes import MeshError, load_link_meshes  # trimesh: ~1 s, only with a view

        try:
            meshes = load_link_meshes(self.robot)
        except MeshError as err:
            log.warning("Rerun view without the robot's meshes: %s", err)
            meshes = {}
        for link, mesh in meshes.items():
            rec.log(f"world/robot/{link}/mesh", rr.Mesh3D(
                vertex_positions=np.asarray(mesh.vertices, np.float32),
                triangle_indices=np.asarray(mesh.faces, np.uint32),
                vertex_normals=np.asarray(mesh.vertex_normals, np.float32), albedo_factor=MESH_RGB), static=True)
        for board in self.robot.spec.boards:
            outline = transform_points(board.link_T_board, board.outline_corners())
            rec.log(f"world/robot/{board.link}/board_{board.name}",
                    rr.LineStrips3D([np.vstack([outline, outline[:1]])], colors=[BOARD_RGB], radii=0.0008),
                    static=True)
        names = self.robot.model.joint_names
        for name in names:
            for group in ("joints", "offsets"):
                main = OFFSET_RGB if group == "offsets" else ESTIMATE_RGB
                rec.log(f"{group}/{name}/estimate", rr.SeriesLines(colors=[main], widths=2.0, names="estimate"),
                        static=True)
                for side in ("plus_sigma", "minus_sigma"):
                    rec.log(f"{group}/{name}/{side}", rr.SeriesLines(colors=[SIGMA_RGB], widths=1.0,
                                                                       names=side.replace("_", " ")), static=True)
            rec.log(f"joints/{name}/reading", rr.SeriesLines(colors=[READING_RGB], widths=1.0, names="reading"),
                    static=True)

    def _log_object_shapes(self) -> None:
        """Each object's solid in its own frame, once: posed by `world/objects/<name>` frame by frame."""
        rr, rec = self._rr, self.recording
        for spec in self.objects:
            shape, path = spec.shape, f"world/objects/{spec.name}/shape"
            if shape.kind == "cylinder":
                rec.log(path, rr.Cylinders3D(lengths=[shape.height], radii=[shape.radius], colors=[OBJECT_RGB],
                                             fill_mode="solid"), static=True)
            else:
                rec.log(path, rr.Boxes3D(half_sizes=[np.asarray(shape.extents) / 2], colors=[OBJECT_RGB],
                                         fill_mode="solid"), static=True)

    def _log_poses(self, estimate: FrameEstimate, image: np.ndarray | None) -> None:
        rr, rec = self._rr, self.recording
        angles = np.array([estimate.joints[name] for name in self.robot.model.joint_names])
        for link, base_T_link in self.robot.model.link_poses(angles).items():
            rec.log(f"world/robot/{link}", rr.Transform3D(translation=base_T_link[:3, 3], mat3x3=base_T_link[:3, :3]))
        for name, located in estimate.objects.items():
            base_T_object = located.base_T_object
            rec.log(f"world/objects/{name}", rr.Transform3D(translation=base_T_object[:3, 3],
                                                            mat3x3=base_T_object[:3, :3]))
        base_T_camera = estimate.base_T_camera
        rec.log("world/camera", rr.Transform3D(translation=base_T_camera[:3, 3], mat3x3=base_T_camera[:3, :3]))
        size = (image.shape[1], image.shape[0]) if image is not None else \
            ((self.camera.width, self.camera.height) if self.camera is not None else None)
        if size is not None:
            rec.log("world/camera/image", rr.Pinhole(image_from_camera=estimate.camera_matrix, resolution=size,
                                                     camera_xyz=rr.ViewCoordinates.RDF,
                                                     image_plane_distance=FRUSTUM_DEPTH_M))

    def _log_corners(self, observations: list[BoardObservation], estimate: FrameEstimate) -> None:
        rr, rec = self._rr, self.recording
        rejected = set(estimate.rejected_markers)
        detected = {i: self._as_taken(p) for o in observations for i, p in zip(o.marker_ids, o.pixels)}
        predicted = {i: self._as_taken(p) for i, p in reprojected_corners(self.robot, estimate, observations).items()}
        kept = sorted(i for i in detected if i not in rejected)
        dropped = sorted(i for i in detected if i in rejected)
        rec.log("world/camera/image/markers", rr.LineStrips2D(
            [np.vstack([detected[i], detected[i][:1]]) for i in kept + dropped], radii=0.6,
            colors=[DETECTED_RGB] * len(kept) + [REJECTED_RGB] * len(dropped), labels=[str(i) for i in kept + dropped]))
        for name, ids, corners, rgb in (("detected", kept, detected, DETECTED_RGB),
                                        ("reprojected", [i for i in kept if i in predicted], predicted, REPROJECTED_RGB),
                                        ("rejected", dropped, detected, REJECTED_RGB)):
            pixels = np.concatenate([corners[i] for i in ids]) if ids else np.zeros((0, 2))
            rec.log(f"world/camera/image/{name}", rr.Points2D(pixels, colors=[rgb], radii=1.5))

    def _as_taken(self, pixels: np.ndarray) -> np.ndarray:
        """Ideal pinhole pixels where the lens put them in the image."""
        return self.camera.distort(pixels) if self.camera is not None else pixels

    def _log_series(self, estimate: FrameEstimate, readings: Mapping[str, float] | None) -> None:
        rr, rec = self._rr, self.recording
        unobserved = set(estimate.unobserved_joints)
        groups = [("joints", estimate.joints, estimate.joint_sigmas)]
        if estimate.offsets is not None:
            groups.append(("offsets", estimate.offsets, estimate.offset_sigmas or {}))
        for group, values, sigmas in groups:
            for name, value in values.items():
                rec.log(f"{group}/{name}/estimate", rr.Scalars(np.degrees(value)))
                sigma = sigmas.get(name)
                if sigma is not None and name not in unobserved:
                    rec.log(f"{group}/{name}/plus_sigma", rr.Scalars(np.degrees(value + sigma)))
                    rec.log(f"{group}/{name}/minus_sigma", rr.Scalars(np.degrees(value - sigma)))
        for name, reading in (readings or {}).items():
            rec.log(f"joints/{name}/reading", rr.Scalars(np.degrees(reading)))


def _status_line(estimate: FrameEstimate) -> str:
    return estimate.status + (": " + "; ".join(estimate.reasons) if estimate.reasons else "")

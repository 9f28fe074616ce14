"""A simulated arm (SO-100, SO-101) on a table (or hanging from a ceiling), seen by one camera: the sim backend.

Frames and units as in fidex: metres, radians, 4x4 `parent_T_child` poses, the robot base
frame for everything the caller sees, OpenCV camera frames (x right, y down, z forward).
Joint angle vectors are in RobotModel joint order; dicts are keyed by joint name.

The world holds physics state that only `command`, `step`, `settle` and `place_object` change.
Reading angles and rendering never change it. Objects (robots/objects) are free bodies on the
table that the fingers can hold through contact (docs/simulation.md).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render on the CPU through EGL (Mesa)

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fidex_graph.model.objects import ObjectSpec  # noqa: E402
from fidex_graph.vision.camera import CameraIntrinsics  # noqa: E402
from fidex_graph.model.robots import Robot  # noqa: E402
from fidex_graph.synthetic.scenes import (DEFAULT_DISTANCE_M, DEFAULT_FOCAL_PX, sample_camera_ring, sample_scene,  # noqa: E402
                                          world_T_base)
from fidex_graph.model.transforms import invert  # noqa: E402
from fidex.service.sim.camera import mujoco_camera_pose  # noqa: E402
from fidex.service.sim.faults import ArmFaults, ServoModel, encoder_readings  # noqa: E402
from fidex.service.sim.mjcf import ROBOT_GROUPS, SimModel, build_model, surface_z  # noqa: E402
from fidex.service.sim.placement import sample_placements  # noqa: E402
from fidex.service.sim.render import OffscreenRenderer  # noqa: E402
from fidex.service.sim.style import SceneStyle  # noqa: E402

SETTLE_CHUNK_S = 0.05  # settle() checks for rest this often (simulated time)
CLEARANCE_M = 0.01  # a placed object keeps this far from the arm's meshes and boards and from other objects


class SimWorldError(ValueError):
    """A request the simulated world cannot serve."""


class SimWorld:
    """The simulated arm with its faults, its scene and its camera.

    `rng` draws the faults (unless given), then the scene style (unless given), then where the
    `objects` stand unless `object_poses` (base_T_object by name) says (placement.sample_placements:
    on the table, in view, clear of the arm and of each other, graspable), so a seed fixes the world,
    and a world without objects is the one it always was. The arm starts at rest with its links and motors at `initial_angles` (rad, default
    zero within the limits) and its servos holding there; gravity has not yet acted, so call
    `settle()` before reading a static pose.
    """

    def __init__(self, robot: Robot, rng: np.random.Generator, camera: CameraIntrinsics, base_T_camera: np.ndarray, *,
                 faults: ArmFaults | None = None, servo: ServoModel = ServoModel(), upside_down: bool = False,
                 style: SceneStyle | None = None, initial_angles: np.ndarray | None = None,
                 objects: tuple[ObjectSpec, ...] = (), object_poses: dict[str, np.ndarray] | None = None):
        if objects and upside_down:
            raise SimWorldError("objects stand on a table: a world hanging from the ceiling has none")
        self.robot = robot
        self.camera = camera
        self.servo = servo
        self.upside_down = upside_down
        self.faults = (ArmFaults.sample(rng, robot.model.joint_names, robot.facts.gripper_joint) if faults is None
                       else faults)
        self.style = SceneStyle.sample(rng) if style is None else style
        self._sensor_rng = np.random.default_rng(rng.integers(2**63))  # the camera's own noise, per render
        self.objects = tuple(objects)
        self._sim: SimModel = build_model(robot, servo, self.faults, self.style, camera, world_T_base(upside_down),
                                          self.objects)
        self._model = self._sim.model
        self._data = mujoco.MjData(self._model)
        self._probe = mujoco.MjData(self._model)  # a second state for kinematic renders at other poses
        self._captured = mujoco.MjData(self._model)  # a frozen copy of the state, for render_captured()
        start = np.clip(np.zeros(len(robot.model.joints)) if initial_angles is None else
                        np.asarray(initial_angles, float), robot.model.lower, robot.model.upper)
        self._data.qpos[self._sim.motor_qpos] = start
        self._data.ctrl[:] = start
        self._renderer = OffscreenRenderer(self._model, camera.width, camera.height)
        self._everything = mujoco.MjvOption()
        self._robot_only = mujoco.MjvOption()
        self._robot_only.geomgroup[:] = 0
        self._robot_only.geomgroup[list(ROBOT_GROUPS)] = 1
        self.set_camera(base_T_camera)
        if object_poses is None and self.objects:
            object_poses = sample_placements(robot, self.objects, rng, camera=camera, base_T_camera=self._base_T_camera,
                                             arm_angles=start, table_z=surface_z(robot), is_clear=self._is_clear)
        for name, base_T_object in (object_poses or {}).items():
            self.place_object(name, base_T_object)
        mujoco.mj_forward(self._model, self._data)

    # ------------------------------------------------------------ physics

    @property
    def time(self) -> float:
        """Simulated time since construction (s)."""
        return float(self._data.time)

    @property
    def true_offsets(self) -> dict[str, float]:
        """The true calibration offsets (rad): true angle = reading + offset."""
        return dict(zip(self.robot.model.joint_names, self.faults.offsets_rad.tolist()))

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        """Send joint targets (rad, the encoders' calibrated frame) to the named servos; the others
        keep theirs. Each servo drives its motor to target + offset, clamped to the joint's limits.
        Returns the targets as the servos took them (calibrated frame, after clamping)."""
        names = self.robot.model.joint_names
        unknown = set(targets) - set(names)
        if unknown:
            raise SimWorldError(f"no joints named {sorted(unknown)} (the robot has {', '.join(names)})")
        taken = {}
        for name, target in targets.items():
            i = self.robot.model.joint_index(name)
            offset = self.faults.offsets_rad[i]
            motor = float(np.clip(target + offset, self.robot.model.lower[i], self.robot.model.upper[i]))
            self._data.ctrl[i] = motor
            taken[name] = motor - offset
        return taken

    def step(self, seconds: float) -> None:
        """Advance the physics by `seconds` (rounded to whole timesteps, at least one)."""
        steps = max(1, int(round(seconds / self._model.opt.timestep)))
        mujoco.mj_step(self._model, self._data, nstep=steps)

    def settle(self, max_seconds: float = 3.0, tolerance: float = 1e-3) -> bool:
        """Step until every joint (motor and play) turns slower than `tolerance` (rad/s) at two checks
        in a row, SETTLE_CHUNK_S apart, or `max_seconds` have passed; whether it came to rest."""
        still = 0
        elapsed = 0.0
        while elapsed < max_seconds - 1e-12:
            chunk = min(SETTLE_CHUNK_S, max_seconds - elapsed)
            self.step(chunk)
            elapsed += chunk
            still = still + 1 if np.max(np.abs(self._data.qvel)) < tolerance else 0
            if still >= 2:
                return True
        return False

    # ------------------------------------------------------------ state

    def link_angles(self) -> np.ndarray:
        """True link-side joint angles (rad, URDF convention): what the camera sees, the ground truth."""
        return self._sim.link_angles(self._data.qpos)

    def motor_angles(self) -> np.ndarray:
        """Motor-side joint angles (rad), before the play."""
        return self._data.qpos[self._sim.motor_qpos].copy()

    def encoder_readings(self) -> dict[str, float]:
        """What the servos report (rad): quantise(motor) - offset, by joint name."""
        readings = encoder_readings(self.motor_angles(), self.faults.offsets_rad, self.servo)
        return dict(zip(self.robot.model.joint_names, readings.tolist()))

    def base_T_links(self) -> dict[str, np.ndarray]:
        """Every link's pose (4x4, m) in the base frame, read from the simulation."""
        return self._link_poses(self._data)

    def base_T_links_at(self, angles: np.ndarray) -> dict[str, np.ndarray]:
        """Every link's pose (4x4, m) in the base frame as the model places it at link angles `angles`
        (rad) without play; the physics state is untouched."""
        self._pose_probe(angles)
        return self._link_poses(self._probe)

    def base_T_objects(self) -> dict[str, np.ndarray]:
        """Every object's true pose (4x4, m) in the base frame, by name."""
        self._refresh(self._data)
        return {name: self._base_T_body(self._data, self._model.geom_bodyid[solid])
                for name, solid in self._sim.object_solid.items()}

    def place_object(self, name: str, base_T_object: np.ndarray) -> None:
        """Put object `name` at `base_T_object` (4x4, m), at rest; it falls or settles from there when stepped."""
        if name not in self._sim.object_qpos:
            raise SimWorldError(f"no object named {name!r} (the world has {', '.join(self._sim.object_qpos) or 'none'})")
        world_T_object = self._sim.world_T_base @ np.asarray(base_T_object, float)
        quaternion = np.zeros(4)
        mujoco.mju_mat2Quat(quaternion, np.ascontiguousarray(world_T_object[:3, :3]).ravel())
        address, dof = self._sim.object_qpos[name], self._sim.object_dof[name]
        self._data.qpos[address:address + 7] = (*world_T_object[:3, 3], *quaternion)
        self._data.qvel[dof:dof + 6] = 0.0

    # ------------------------------------------------------------ camera and rendering

    @property
    def base_T_camera(self) -> np.ndarray:
        return self._base_T_camera.copy()

    def set_camera(self, base_T_camera: np.ndarray) -> None:
        """Move the camera (4x4 OpenCV camera pose in the base frame, m)."""
        self._base_T_camera = self._place_camera(self._sim.main_camera, base_T_camera)

    def render(self, base_T_camera: np.ndarray | None = None) -> np.ndarray:
        """What the camera sees, through the style's blur and sensor noise: BGR uint8 (height, width, 3).
        `base_T_camera` (4x4, m): what another camera with the same intrinsics sees from there instead."""
        return self._render_camera(self._data, base_T_camera)

    def capture(self) -> None:
        """Freeze the present state for render_captured(). Cheap (a copy of the state), so a caller
        that steps the physics in another thread takes it under its lock and renders outside it."""
        mujoco.mj_copyData(self._captured, self._model, self._data)

    def render_captured(self, base_T_camera: np.ndarray | None = None) -> np.ndarray:
        """render() of the state at the last capture(); the physics may move on meanwhile."""
        return self._render_camera(self._captured, base_T_camera)

    def _render_camera(self, data: mujoco.MjData, base_T_camera: np.ndarray | None = None) -> np.ndarray:
        """Through the main camera, or (another camera's pose given) the probe camera put there."""
        camera_id = self._sim.main_camera
        if base_T_camera is not None:
            camera_id = self._sim.probe_camera
            self._place_camera(camera_id, base_T_camera)
        self._refresh(data)
        bgr = np.ascontiguousarray(self._renderer.rgb(data, camera_id, self._everything)[:, :, ::-1])
        if self.style.blur_sigma_px > 0:
            bgr = cv2.GaussianBlur(bgr, (0, 0), self.style.blur_sigma_px)
        if self.style.noise_std > 0:
            noisy = bgr + self._sensor_rng.normal(0.0, self.style.noise_std, bgr.shape)
            bgr = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
        return bgr

    def render_depth(self) -> np.ndarray:
        """Depth along the optical axis (camera-frame z, m) of every pixel, float32 (height, width)."""
        self._refresh(self._data)
        return self._renderer.depth(self._data, self._sim.main_camera, self._everything)

    def render_segmentation(self) -> np.ndarray:
        """int32 (height, width): the link index (RobotModel.links order) seen at each pixel, boards
        counting as their link's, or -1 for the table, the ceiling and the background."""
        self._refresh(self._data)
        return self._links_seen(self._data, self._sim.main_camera, self._everything)

    def render_boards_seen(self) -> np.ndarray:
        """int32 (height, width): the board index (robot.spec.boards order) seen at each pixel, or -1
        where a link, the table or the background is seen: what of each board is not occluded."""
        self._refresh(self._data)
        geoms = self._renderer.geom_ids(self._data, self._sim.main_camera, self._everything)
        return np.where(geoms >= 0, self._sim.geom_board[np.maximum(geoms, 0)], -1).astype(np.int32)

    def render_robot_mask_at(self, angles: np.ndarray, base_T_camera: np.ndarray) -> np.ndarray:
        """bool (height, width): where the robot alone (links and boards, nothing else in the scene)
        would appear at link angles `angles` (rad, no play) from camera pose `base_T_camera`."""
        self._pose_probe(angles)
        self._place_camera(self._sim.probe_camera, base_T_camera)
        self._refresh(self._probe)
        return self._links_seen(self._probe, self._sim.probe_camera, self._robot_only) >= 0

    def close(self) -> None:
        self._renderer.close()

    def __enter__(self) -> "SimWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ internals

    def _place_camera(self, camera_id: int, base_T_camera: np.ndarray) -> np.ndarray:
        base_T_camera = np.array(base_T_camera, float)
        if base_T_camera.shape != (4, 4):
            raise SimWorldError("base_T_camera must be a 4x4 transform")
        position, quaternion = mujoco_camera_pose(self._sim.world_T_base @ base_T_camera)
        self._model.cam_pos[camera_id] = position
        self._model.cam_quat[camera_id] = quaternion
        return base_T_camera

    def _pose_probe(self, angles: np.ndarray) -> None:
        angles = np.asarray(angles, float)
        if angles.shape != (len(self.robot.model.joints),):
            raise SimWorldError(f"angles must have shape ({len(self.robot.model.joints)},)")
        self._probe.qpos[:] = self._model.qpos0  # zero angles, and objects at their build pose (a valid quaternion)
        self._probe.qpos[self._sim.motor_qpos] = angles

    def _refresh(self, data: mujoco.MjData) -> None:
        """Recompute poses from qpos (mj_step leaves them one step behind) and the cameras' placement.
        Position-level only, so physics is untouched."""
        mujoco.mj_kinematics(self._model, data)
        mujoco.mj_comPos(self._model, data)
        mujoco.mj_camlight(self._model, data)

    def _link_poses(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        self._refresh(data)
        return {link: self._base_T_body(data, body) for link, body in zip(self.robot.model.links, self._sim.link_bodies)}

    def _base_T_body(self, data: mujoco.MjData, body: int) -> np.ndarray:
        """A body's pose (4x4, m) in the base frame, from poses already computed."""
        world_T_body = np.eye(4)
        world_T_body[:3, :3] = data.xmat[body].reshape(3, 3)
        world_T_body[:3, 3] = data.xpos[body]
        return invert(self._sim.world_T_base) @ world_T_body

    def _is_clear(self, spec: ObjectSpec, base_T_object: np.ndarray, placed: dict[str, np.ndarray]) -> bool:
        """Whether the object at `base_T_object` keeps CLEARANCE_M from the arm's meshes and boards (their
        convex hulls, in the present state) and from the objects `placed` (name -> pose), which are put there."""
        for name, pose in {**placed, spec.name: base_T_object}.items():
            self.place_object(name, pose)
        mujoco.mj_kinematics(self._model, self._data)
        solid = self._sim.object_solid[spec.name]
        others = [g for g in range(self._model.ngeom) if self._model.geom_group[g] in ROBOT_GROUPS]
        others += [self._sim.object_solid[name] for name in placed]
        fromto = np.zeros(6)
        return all(mujoco.mj_geomDistance(self._model, self._data, solid, other, CLEARANCE_M, fromto) >= CLEARANCE_M
                   for other in others)

    def _links_seen(self, data: mujoco.MjData, camera_id: int, option: mujoco.MjvOption) -> np.ndarray:
        geoms = self._renderer.geom_ids(data, camera_id, option)
        return np.where(geoms >= 0, self._sim.geom_link[np.maximum(geoms, 0)], -1).astype(np.int32)


def sample_world(robot: Robot, rng: np.random.Generator, camera: CameraIntrinsics | None = None, *,
                 upside_down: bool = False, faults: ArmFaults | None = None, style: SceneStyle | None = None,
                 distance_range: tuple[float, float] = DEFAULT_DISTANCE_M,
                 elevation_deg_range: tuple[float, float] = (30.0, 65.0), settle_seconds: float = 3.0,
                 objects: tuple[ObjectSpec, ...] = ()) -> SimWorld:
    """A seeded world like fidex_graph.synthetic.scenes's scenes, at rest.

    synthetic.sample_scene draws the intended link angles and a camera that sees at least three
    boards; the arm starts there, is commanded to hold them (targets = angles - true offsets, as a
    perfectly calibrated user would send) and settles under gravity, so its true angles end up
    within the play and the servos' compliance of the intended ones. `camera` defaults to
    sample_scene's (f = 900 px, 1280x720). `objects` stand where SimWorld's rng puts them.
    """
    scene = sample_scene(robot, rng, camera, distance_range=distance_range, elevation_deg_range=elevation_deg_range,
                         upside_down=upside_down)
    world = SimWorld(robot, rng, scene.camera, scene.base_T_camera, faults=faults, upside_down=upside_down,
                     style=style, initial_angles=scene.angles, objects=objects)
    world.command(dict(zip(robot.model.joint_names, (scene.angles - world.faults.offsets_rad).tolist())))
    world.settle(settle_seconds)
    return world


def sample_world_at_scale(robot: Robot, rng: np.random.Generator, camera: CameraIntrinsics | None = None,
                          **options) -> SimWorld:
    """sample_world with the camera's distance scaled by its focal length against DEFAULT_FOCAL_PX,
    so the markers keep the pixel size they have in the default scenes at any image size."""
    return sample_world(robot, rng, camera, distance_range=distance_range_at_scale(camera), **options)


def distance_range_at_scale(camera: CameraIntrinsics | None) -> tuple[float, float]:
    """DEFAULT_DISTANCE_M (m) scaled by `camera`'s focal length against DEFAULT_FOCAL_PX: the markers
    keep their pixel size at any image size."""
    scale = 1.0 if camera is None else camera.camera_matrix[0, 0] / DEFAULT_FOCAL_PX
    return tuple(d * scale for d in DEFAULT_DISTANCE_M)


def camera_ring(world: SimWorld, rng: np.random.Generator, count: int) -> dict[str, np.ndarray]:
    """`count` named cameras (cam0, cam1, ...) around the arm: the world's own camera first, the others
    90 degrees apart in azimuth (fidex_graph.synthetic.scenes.sample_camera_ring), at the distances
    sample_world_at_scale puts the first, all with the world's intrinsics. Poses 4x4 (m), base frame."""
    poses = sample_camera_ring(world.robot, rng, world.base_T_camera, count,
                               distance_range=distance_range_at_scale(world.camera), upside_down=world.upside_down)
    return {f"cam{k}": pose for k, pose in enumerate(poses)}

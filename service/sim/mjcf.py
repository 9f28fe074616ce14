"""The MuJoCo model of a robot wearing its exoskeleton, built from the project's own data.

Kinematics come from the URDF through `RobotModel`, meshes through the URDF's visuals
(fidex_graph.model.meshes resolves their files), boards from exoskeleton.toml. Nothing is copied
from another model; the MJCF is generated as a string and every mesh and texture is handed
to MuJoCo in memory.

Bodies, per joint j with child link c:

    parent link --(at parent_T_child_zero) rotor body, hinge "<j>/motor" (the servo's output,
    position actuator "<j>") --> link body c, hinge "<j>/play" limited to +-backlash

so the link angle in the URDF convention is qpos[motor] + qpos[play]. A joint without play
has no "<j>/play" hinge: its link is welded to the rotor. The base link is fixed in the world
at world_T_base (fidex_graph.synthetic.scenes: z up, the base turned over when hanging from a
ceiling). The mounting surface (table or ceiling) is the plane base z = 0.

Link mass properties come from the meshes (trimesh), at PRINTED_DENSITY for printed parts and
SERVO_DENSITY for servos. Boards are massless.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless: render on the CPU through EGL (Mesa)

import xml.etree.ElementTree as ElementTree  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402
import yourdfpy  # noqa: E402

from fidex_graph.vision.camera import CameraIntrinsics  # noqa: E402
from fidex_graph.model.exoskeleton import BoardSpec  # noqa: E402
from fidex_graph.model.meshes import MeshError, resolve_mesh_filename  # noqa: E402
from fidex_graph.model.objects import ObjectSpec  # noqa: E402
from fidex_graph.model.robot_model import Joint  # noqa: E402
from fidex_graph.model.robots import Robot  # noqa: E402
from fidex_graph.model.transforms import invert  # noqa: E402
from fidex.service.sim.camera import fovy_deg  # noqa: E402
from fidex.service.sim.faults import ArmFaults, FaultError, ServoModel  # noqa: E402
from fidex.service.sim.style import SceneStyle  # noqa: E402
from fidex.service.sim.textures import board_texture, png_bytes, table_texture  # noqa: E402

TIMESTEP_S = 0.001  # physics step: at 2 ms the stiff play (PLAY_SOLREF) made some links hunt between its stops
# The play's end stops and friction: stiff and critically damped. With MuJoCo's default softness a
# loaded link sinks ~0.2 deg past the stops and an unloaded one creeps through its friction; with
# these, the link passes a stop by ~2e-6 rad under full load.
PLAY_SOLREF = (0.004, 1.0)
PLAY_SOLIMP = (0.9999, 0.9999, 0.001)
PRINTED_DENSITY = 750.0  # kg/m^3: PLA (1240) printed with walls and partial infill (assumed)
SERVO_DENSITY = 1500.0  # kg/m^3: about 54 g per STS3215 mesh volume (assumed)
SERVO_VISUAL_SUFFIX = "_Motor"  # the SO-100 URDF names each link's servo visual <part>_Motor
ROTOR_MASS_KG = 1e-3  # the rotor body's own mass; its inertia is the joint's armature
ROTOR_INERTIA = 1e-8  # kg m^2, each principal axis
BOARD_THICKNESS_M = 0.002  # the printed board's thickness, behind its face
# A slab's triangles, counter-clockwise seen from outside, over the face's corners 0-3 (OpenCV order,
# board z = 0) and the back's 4-7 (the same corners at z = -thickness).
SLAB_TRIANGLES = np.array([[0, 3, 2], [0, 2, 1], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                           [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
SURFACE_HALF_SIZE_M = (0.5, 0.4)  # the mounting surface, along base x and y
SURFACE_AHEAD_M = 0.1  # the surface's centre lies this far in front of the base origin (robot.toml workspace.front)
SURFACE_DROP_M = 0.0005  # just below the base's bottom face, on robot.toml's mounting plane
SHADOW_MAP_PX = 2048
ZNEAR_M, ZFAR_M = 0.01, 20.0  # clipping planes (the model's extent is 1 m, so these are in metres)
ROBOT_GROUPS = (0, 1)  # geom groups: 0 link meshes, 1 boards
SURFACE_GROUP = 2  # the mounting surface, and objects with their boards
HIDDEN_GROUP = 3  # the fingers' collision hulls: MuJoCo draws groups 0-2 unless told otherwise
# Who touches whom: MuJoCo collides two geoms when one's contype shares a bit with the other's conaffinity.
# Objects have both bits, the surface and the fingers only the affinity, links and boards neither.
TOUCHES_OBJECTS = 1
# Objects are printed like the arm (PRINTED_DENSITY): the puck weighs 46 g, the cube 48 g. Dry PLA slides on
# PLA, or on a wooden or laminate table, at a friction coefficient of about 0.3-0.5: 0.4 for every surface
# that touches an object. Torsional friction (condim 4), 2 mm times the normal force, is what a contact
# patch a few mm across resists turning with; it keeps a held object from swinging about the jaws' line.
OBJECT_FRICTION = (0.4, 0.002, 0.0)  # sliding, torsional (m), rolling (m)
OBJECT_CONDIM = 4
# Contacts as stiff as the 1 ms step allows (MuJoCo's default 0.02 s lets a squeezed object sink mm into
# the fingers), with elliptic friction cones and frictional impedance 10x the normal's, so a held object
# does not creep through the fingers' friction: MuJoCo's advice for grasping.
CONTACT_SOLREF = (0.002, 1.0)
FRICTION_CONE, IMPEDANCE_RATIO = "elliptic", 10.0
# Even so, a puck squeezed between the SO-100's fingers at 0.57 rad, a wedge opening 32 deg towards the tips,
# slid out within 0.5 s of lifting at friction 0.4 (the wedge holds from 0.29 up). MuJoCo's noslip pass
# removes that slip; it also touches the joints' friction, so only a world with objects has it.
NOSLIP_ITERATIONS = 10
BOARD_LIFT_M = 1e-4  # an object's board face stands this far off its face: coplanar faces would flicker
MAIN_CAMERA, PROBE_CAMERA = "main", "probe"


@dataclass(frozen=True)
class SimModel:
    """A compiled model and where each of fidex's names lives in it."""

    model: mujoco.MjModel
    world_T_base: np.ndarray  # 4x4 base pose in the world (m)
    link_bodies: np.ndarray  # (n_links,) body id of each link, RobotModel.links order
    motor_qpos: np.ndarray  # (n_joints,) qpos address of each motor hinge
    play_qpos: np.ndarray  # (n_joints,) qpos address of each play hinge, -1 without play
    geom_link: np.ndarray  # (ngeom,) link index each geom belongs to, -1 for the scene
    geom_board: np.ndarray  # (ngeom,) index in spec.boards of the board each geom is, -1 for other geoms
    main_camera: int  # camera id the world renders through
    probe_camera: int  # camera id for renders at other poses (robot masks)
    object_qpos: dict[str, int]  # object name -> qpos address of its free joint (position, then quaternion w x y z)
    object_dof: dict[str, int]  # object name -> dof address of its free joint (linear, then angular velocity)
    object_solid: dict[str, int]  # object name -> geom id of its solid

    def link_angles(self, qpos: np.ndarray) -> np.ndarray:
        """Link-side joint angles (rad, URDF convention) from a qpos vector."""
        play = np.where(self.play_qpos >= 0, qpos[np.maximum(self.play_qpos, 0)], 0.0)
        return qpos[self.motor_qpos] + play


@dataclass(frozen=True)
class _Visual:
    link: str
    name: str  # the URDF visual's name
    mesh: trimesh.Trimesh  # in the link frame (m)


def build_model(robot: Robot, servo: ServoModel, faults: ArmFaults, style: SceneStyle,
                camera: CameraIntrinsics, world_T_base: np.ndarray, objects: tuple[ObjectSpec, ...] = ()) -> SimModel:
    """Compile the scene: robot, boards, mounting surface, lights, two cameras sized for `camera`, and
    `objects` standing at the base origin (the world places them)."""
    joints = robot.model.joints
    if len(faults.backlash_rad) != len(joints):
        raise FaultError(f"faults are for {len(faults.backlash_rad)} joints; the robot has {len(joints)}")
    visuals = _load_visuals(robot)
    assets: dict[str, bytes] = {}
    root = ElementTree.Element("mujoco", model=f"{robot.name}_sim")
    ElementTree.SubElement(root, "compiler", angle="radian", inertiafromgeom="false", autolimits="true")
    ElementTree.SubElement(root, "option", timestep=_f(TIMESTEP_S), integrator="implicitfast", cone=FRICTION_CONE,
                           impratio=_f(IMPEDANCE_RATIO), noslip_iterations=str(NOSLIP_ITERATIONS if objects else 0))
    ElementTree.SubElement(root, "statistic", extent="1", center="0 0 0")
    _add_visual_settings(root, style, camera)
    asset = ElementTree.SubElement(root, "asset")
    _add_materials(asset, assets, style)
    world = ElementTree.SubElement(root, "worldbody")
    _add_lights(world, style, upside_down=world_T_base[2, 2] < 0)
    fovy = _f(fovy_deg(camera))
    for name in (MAIN_CAMERA, PROBE_CAMERA):
        ElementTree.SubElement(world, "camera", name=name, mode="fixed", fovy=fovy)
    _add_surface(world, world_T_base, SURFACE_AHEAD_M * robot.facts.base_front + (0.0, 0.0, surface_z(robot)))

    bodies = {robot.model.root: _add_body(world, robot.model.root, world_T_base)}
    frames = {frame.name: frame for frame in robot.model.frames}
    for link in robot.model.links:
        link_visuals = [v for v in visuals if v.link == link]
        if link in frames:  # a fixed joint's child: welded to its body (links lists frames after bodies)
            bodies[link] = _add_body(bodies[frames[link].body], link, frames[link].body_T_frame)
            _add_inertial(bodies[link], link_visuals)
        elif link != robot.model.root:
            index = robot.model.joints_to(link)[-1]
            joint = joints[index]
            bodies[link] = _add_jointed_link(bodies[joint.parent], joint, float(faults.backlash_rad[index]), servo,
                                             link_visuals)
        for visual in link_visuals:
            _add_mesh_geom(bodies[link], asset, assets, visual)
        for board in (b for b in robot.spec.boards if b.link == link):
            _add_board(bodies[link], asset, assets, board, robot.spec.dictionary, style, board_geom_name(board),
                       group=ROBOT_GROUPS[1])
    if robot.facts.fingers is not None:
        _add_finger_hulls(bodies, asset, assets, robot, visuals)
    for spec in objects:
        _add_object(world, asset, assets, spec, world_T_base, style)
    actuators = ElementTree.SubElement(root, "actuator")
    for joint in joints:
        limits = {"ctrlrange": _f(joint.lower, joint.upper)} if np.isfinite([joint.lower, joint.upper]).all() else {}
        ElementTree.SubElement(actuators, "position", name=joint.name, joint=f"{joint.name}/motor", kp=_f(servo.kp),
                               forcerange=_f(-servo.force_limit, servo.force_limit), **limits)
    model = mujoco.MjModel.from_xml_string(ElementTree.tostring(root, encoding="unicode"), assets)
    return _index(model, robot, world_T_base, objects)


# ---------------------------------------------------------------- robot


def _load_visuals(robot: Robot) -> list[_Visual]:
    """Every URDF <visual> mesh, in its link frame (m)."""
    urdf_paths = sorted(Path(robot.folder).glob("*.urdf"))
    if len(urdf_paths) != 1:
        raise MeshError(f"{robot.folder}: expected one .urdf file, found {len(urdf_paths)}")
    urdf = yourdfpy.URDF.load(str(urdf_paths[0]), build_scene_graph=False, load_meshes=False)
    out = []
    for link in urdf.robot.links:
        for k, visual in enumerate(link.visuals):
            element = visual.geometry.mesh
            if element is None:
                raise MeshError(f"{urdf_paths[0]}: visual {visual.name!r} is not a mesh")
            mesh = trimesh.load(str(resolve_mesh_filename(element.filename, urdf_paths[0].parent)), force="mesh")
            if element.scale is not None:
                mesh.apply_scale(element.scale)
            if visual.origin is not None:
                mesh.apply_transform(np.asarray(visual.origin, float))
            out.append(_Visual(link.name, visual.name or f"{link.name}_{k}", mesh))
    return out


def _is_servo(visual: _Visual) -> bool:
    return visual.name.endswith(SERVO_VISUAL_SUFFIX)


def mass_properties(parts: list[tuple[trimesh.Trimesh, float]]) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass (kg), centre of mass (3,, m) and inertia about it (3x3, kg m^2) of meshes (m) at densities (kg/m^3)."""
    masses = np.array([density * mesh.volume for mesh, density in parts])
    centres = np.array([mesh.center_mass for mesh, _ in parts])
    total = float(masses.sum())
    centre = masses @ centres / total
    inertia = np.zeros((3, 3))
    for (mesh, density), mass, c in zip(parts, masses, centres):
        d = c - centre
        # trimesh's moment_inertia is about the part's own centre of mass, at the mesh's density (1 unless set)
        own = density / mesh.density * np.asarray(mesh.moment_inertia)
        inertia += own + mass * (d @ d * np.eye(3) - np.outer(d, d))
    return total, centre, inertia


def _link_mass(visuals: list[_Visual]) -> tuple[float, np.ndarray, np.ndarray]:
    return mass_properties([(v.mesh, SERVO_DENSITY if _is_servo(v) else PRINTED_DENSITY) for v in visuals])


def _add_body(parent: ElementTree.Element, name: str, parent_T_body: np.ndarray) -> ElementTree.Element:
    return ElementTree.SubElement(parent, "body", name=name, pos=_f(*parent_T_body[:3, 3]),
                                  quat=_f(*_quaternion(parent_T_body[:3, :3])))


def _add_jointed_link(parent: ElementTree.Element, joint: Joint, backlash: float, servo: ServoModel,
                      visuals: list[_Visual]) -> ElementTree.Element:
    """The rotor body with the motor hinge, and in it the link body with its mass and the play hinge."""
    rotor = _add_body(parent, f"{joint.name}/rotor", joint.parent_T_child_zero)
    ElementTree.SubElement(rotor, "inertial", pos="0 0 0", mass=_f(ROTOR_MASS_KG),
                           diaginertia=_f(*[ROTOR_INERTIA] * 3))
    axis = _f(*joint.axis)
    ElementTree.SubElement(rotor, "joint", name=f"{joint.name}/motor", type="hinge", axis=axis,
                           damping=_f(servo.damping), frictionloss=_f(servo.frictionloss), armature=_f(servo.armature))
    body = _add_body(rotor, joint.child, np.eye(4))
    _add_inertial(body, visuals)
    if backlash > 0:
        ElementTree.SubElement(body, "joint", name=f"{joint.name}/play", type="hinge", axis=axis,
                               range=_f(-backlash, backlash), damping=_f(servo.backlash_damping),
                               frictionloss=_f(servo.backlash_frictionloss), solreflimit=_f(*PLAY_SOLREF),
                               solimplimit=_f(*PLAY_SOLIMP), solreffriction=_f(*PLAY_SOLREF),
                               solimpfriction=_f(*PLAY_SOLIMP))
    return body


def _add_inertial(body: ElementTree.Element, visuals: list[_Visual]) -> None:
    """The body's mass from its meshes; a body without any gets a rotor's token mass."""
    if visuals:
        mass, centre, inertia = _link_mass(visuals)
        ElementTree.SubElement(body, "inertial", pos=_f(*centre), mass=_f(mass),
                               fullinertia=_f(*np.diag(inertia), inertia[0, 1], inertia[0, 2], inertia[1, 2]))
    else:
        ElementTree.SubElement(body, "inertial", pos="0 0 0", mass=_f(ROTOR_MASS_KG),
                               diaginertia=_f(*[ROTOR_INERTIA] * 3))


def _add_mesh_geom(body: ElementTree.Element, asset: ElementTree.Element, assets: dict[str, bytes],
                   visual: _Visual) -> None:
    name = f"{visual.link}/{visual.name}"
    assets[_file(name, "stl")] = visual.mesh.export(file_type="stl")
    ElementTree.SubElement(asset, "mesh", name=name, file=_file(name, "stl"))
    ElementTree.SubElement(body, "geom", name=name, type="mesh", mesh=name, group=str(ROBOT_GROUPS[0]),
                           material="servo" if _is_servo(visual) else "part", contype="0", conaffinity="0")


def board_geom_name(board: BoardSpec) -> str:
    """The geom (and its mesh, texture and material) that is `board`."""
    return f"board/{board.name}"


def _add_board(body: ElementTree.Element, asset: ElementTree.Element, assets: dict[str, bytes], board: BoardSpec,
               dictionary: cv2.aruco.Dictionary, style: SceneStyle, name: str, group: int,
               lift_m: float = 0.0) -> None:
    """The board as a slab BOARD_THICKNESS_M thick behind its printed face (board z = lift_m), geom `name`."""
    texture = board_texture(board, dictionary, style.ink_level)
    assets[_file(name, "png")] = png_bytes(texture.image)
    ElementTree.SubElement(asset, "texture", name=name, type="2d", file=_file(name, "png"))
    ElementTree.SubElement(asset, "material", name=name, texture=name, rgba=_f(*style.paper_rgb, 1.0),
                           specular="0.05", shininess="0.1")
    face = board.outline_corners() + (0.0, 0.0, lift_m)
    back = face - (0.0, 0.0, BOARD_THICKNESS_M)
    # The back and the edges repeat the face's corner texels, which are blank paper.
    ElementTree.SubElement(asset, "mesh", name=name, vertex=_f(*face.ravel(), *back.ravel()),
                           texcoord=_f(*texture.texcoords.ravel(), *texture.texcoords.ravel()),
                           face=" ".join(str(i) for i in SLAB_TRIANGLES.ravel()))
    ElementTree.SubElement(body, "geom", name=name, type="mesh", mesh=name, material=name, group=str(group),
                           pos=_f(*board.link_T_board[:3, 3]), quat=_f(*_quaternion(board.link_T_board[:3, :3])),
                           contype="0", conaffinity="0")


def _add_finger_hulls(bodies: dict[str, ElementTree.Element], asset: ElementTree.Element, assets: dict[str, bytes],
                      robot: Robot, visuals: list[_Visual]) -> None:
    """Each finger's collision hull: its link's printed part beyond `fingers_from` along the approach (the
    jaw's cut where that plane lies at the jaw's zero angle), in HIDDEN_GROUP. Hulls of the fingers alone,
    because MuJoCo collides a mesh by its convex hull, and the whole fixed jaw's would fill the gap."""
    fingers = robot.facts.fingers
    jaw = robot.model.joints[robot.model.joint_index(robot.facts.gripper_joint)]
    link_T_jaw = invert(robot.model.body_T_link(fingers.link)) @ jaw.parent_T_child_zero
    for link, link_T_part in ((fingers.link, np.eye(4)), (jaw.child, link_T_jaw)):
        part_T_link = invert(link_T_part)
        plane_origin = part_T_link[:3, :3] @ (fingers.approach * fingers.fingers_from_m) + part_T_link[:3, 3]
        for visual in (v for v in visuals if v.link == link and not _is_servo(v)):
            finger = visual.mesh.slice_plane(plane_origin, part_T_link[:3, :3] @ fingers.approach, cap=True)
            if len(finger.faces) == 0:
                continue
            name = f"{visual.link}/{visual.name}/finger"
            assets[_file(name, "stl")] = finger.convex_hull.export(file_type="stl")
            ElementTree.SubElement(asset, "mesh", name=name, file=_file(name, "stl"))
            ElementTree.SubElement(bodies[link], "geom", name=name, type="mesh", mesh=name, group=str(HIDDEN_GROUP),
                                   contype="0", conaffinity=str(TOUCHES_OBJECTS), friction=_f(*OBJECT_FRICTION),
                                   solref=_f(*CONTACT_SOLREF))


def object_body_name(spec: ObjectSpec) -> str:
    """The free body (and its free joint) that is the object."""
    return f"object/{spec.name}"


def _add_object(world: ElementTree.Element, asset: ElementTree.Element, assets: dict[str, bytes], spec: ObjectSpec,
                world_T_base: np.ndarray, style: SceneStyle) -> None:
    """The object as a free body at the base origin: its solid (printed, PRINTED_DENSITY), its boards."""
    name = object_body_name(spec)
    body = _add_body(world, name, world_T_base)
    ElementTree.SubElement(body, "freejoint", name=name)
    mass, centre, inertia = mass_properties([(_solid_mesh(spec), PRINTED_DENSITY)])
    ElementTree.SubElement(body, "inertial", pos=_f(*centre), mass=_f(mass),
                           fullinertia=_f(*np.diag(inertia), inertia[0, 1], inertia[0, 2], inertia[1, 2]))
    half = spec.shape.extents / 2
    size = (half[0], half[2]) if spec.shape.kind == "cylinder" else tuple(half)
    ElementTree.SubElement(body, "geom", name=f"{name}/solid", type=spec.shape.kind, size=_f(*size), material="part",
                           group=str(SURFACE_GROUP), contype=str(TOUCHES_OBJECTS), conaffinity=str(TOUCHES_OBJECTS),
                           condim=str(OBJECT_CONDIM), friction=_f(*OBJECT_FRICTION), solref=_f(*CONTACT_SOLREF))
    for board in spec.boards:
        _add_board(body, asset, assets, board, spec.fiducials.dictionary, style, f"{name}/board/{board.name}",
                   group=SURFACE_GROUP, lift_m=BOARD_LIFT_M)


def _solid_mesh(spec: ObjectSpec) -> trimesh.Trimesh:
    """The object's solid as a mesh in its frame, for its mass properties (a 128-sided cylinder is 0.04 % light)."""
    if spec.shape.kind == "cylinder":
        return trimesh.creation.cylinder(radius=spec.shape.radius, height=spec.shape.height, sections=128)
    return trimesh.creation.box(spec.shape.extents)


# ---------------------------------------------------------------- scene


def _add_visual_settings(root: ElementTree.Element, style: SceneStyle, camera: CameraIntrinsics) -> None:
    visual = ElementTree.SubElement(root, "visual")
    ElementTree.SubElement(visual, "global", offwidth=str(camera.width), offheight=str(camera.height))
    ElementTree.SubElement(visual, "quality", shadowsize=str(SHADOW_MAP_PX))
    ElementTree.SubElement(visual, "map", znear=_f(ZNEAR_M), zfar=_f(ZFAR_M))
    ElementTree.SubElement(visual, "headlight", ambient=_f(*[style.ambient] * 3), diffuse="0 0 0", specular="0 0 0")
    ElementTree.SubElement(visual, "rgba", haze="0 0 0 0")


def _add_materials(asset: ElementTree.Element, assets: dict[str, bytes], style: SceneStyle) -> None:
    assets["surface.png"] = png_bytes(table_texture(style.table_rgb, style.table_texture_seed))
    background = np.asarray(style.background_rgb)
    ElementTree.SubElement(asset, "texture", name="background", type="skybox", builtin="gradient",
                           rgb1=_f(*np.clip(1.15 * background, 0, 1)), rgb2=_f(*0.7 * background),
                           width="64", height="64")
    ElementTree.SubElement(asset, "texture", name="surface", type="2d", file="surface.png")
    ElementTree.SubElement(asset, "material", name="surface", texture="surface", specular="0.1", shininess="0.2")
    ElementTree.SubElement(asset, "material", name="part", rgba=_f(*style.part_rgb, 1.0), specular="0.3",
                           shininess="0.3")
    ElementTree.SubElement(asset, "material", name="servo", rgba=_f(*style.servo_rgb, 1.0), specular="0.4",
                           shininess="0.5")
    ElementTree.SubElement(asset, "material", name="paper", rgba=_f(*style.paper_rgb, 1.0), specular="0.05")


def _add_lights(world: ElementTree.Element, style: SceneStyle, upside_down: bool) -> None:
    """Directional lights; under a ceiling they shine up from the room instead of through the ceiling."""
    for k, (direction, intensity) in enumerate(zip(style.light_directions, style.light_intensities)):
        direction = direction * (1.0, 1.0, -1.0) if upside_down else direction
        ElementTree.SubElement(world, "light", name=f"light{k}", directional="true", dir=_f(*direction),
                               diffuse=_f(*[intensity] * 3), specular=_f(*[0.3 * intensity] * 3),
                               castshadow="true" if style.shadows and k == 0 else "false")


def surface_z(robot: Robot) -> float:
    """Base z (m) of the mounting surface's plane: what objects stand on."""
    return robot.facts.mounting_plane_z - SURFACE_DROP_M


def _add_surface(world: ElementTree.Element, world_T_base: np.ndarray, base_p_centre: np.ndarray) -> None:
    """The mounting surface, centred on `base_p_centre` (m)."""
    base_T_surface = np.eye(4)
    base_T_surface[:3, 3] = base_p_centre
    world_T_surface = world_T_base @ base_T_surface
    ElementTree.SubElement(world, "geom", name="mounting_surface", type="plane",
                           size=_f(*SURFACE_HALF_SIZE_M, 0.01), pos=_f(*world_T_surface[:3, 3]),
                           quat=_f(*_quaternion(world_T_surface[:3, :3])), material="surface",
                           group=str(SURFACE_GROUP), contype="0", conaffinity=str(TOUCHES_OBJECTS),
                           friction=_f(*OBJECT_FRICTION), solref=_f(*CONTACT_SOLREF))


def _index(model: mujoco.MjModel, robot: Robot, world_T_base: np.ndarray, objects: tuple[ObjectSpec, ...]) -> SimModel:
    links = robot.model.links
    link_bodies = np.array([model.body(link).id for link in links])
    motor_qpos = np.array([model.jnt_qposadr[model.joint(f"{j.name}/motor").id] for j in robot.model.joints])
    play_qpos = np.array([model.jnt_qposadr[model.joint(f"{j.name}/play").id] if _has_joint(model, f"{j.name}/play")
                          else -1 for j in robot.model.joints])
    body_link = np.full(model.nbody, -1)
    body_link[link_bodies] = np.arange(len(links))
    geom_link = body_link[model.geom_bodyid]
    geom_link[model.geom_group == SURFACE_GROUP] = -1
    geom_board = np.full(model.ngeom, -1)
    for index, board in enumerate(robot.spec.boards):
        geom_board[model.geom(board_geom_name(board)).id] = index
    object_joints = [model.joint(object_body_name(spec)).id for spec in objects]
    return SimModel(model, world_T_base, link_bodies, motor_qpos, play_qpos, geom_link, geom_board,
                    model.camera(MAIN_CAMERA).id, model.camera(PROBE_CAMERA).id,
                    {spec.name: int(model.jnt_qposadr[j]) for spec, j in zip(objects, object_joints)},
                    {spec.name: int(model.jnt_dofadr[j]) for spec, j in zip(objects, object_joints)},
                    {spec.name: model.geom(f"{object_body_name(spec)}/solid").id for spec in objects})


def _has_joint(model: mujoco.MjModel, name: str) -> bool:
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) >= 0


def _f(*values: float) -> str:
    return " ".join(f"{float(v):.15g}" for v in values)


def _quaternion(rotation: np.ndarray) -> np.ndarray:
    out = np.zeros(4)
    mujoco.mju_mat2Quat(out, np.ascontiguousarray(rotation, float).ravel())
    return out


def _file(name: str, extension: str) -> str:
    """An in-memory asset's file name: MuJoCo reads a '/' in a file name as a folder."""
    return f"{name.replace('/', '__')}.{extension}"

"""Kinematic model of a serial robot, read once from a URDF and evaluated in numpy.

Each revolute joint places its child at `parent_T_child_zero` and then rotates it about
`axis` (child frame, unit vector) by the joint angle, at the child origin — the URDF and
MuJoCo convention. The file is read with lxml (`_read_urdf`); forward kinematics is our own code
so the estimator can take analytic derivatives.

Fixed joints are folded away: a link hung from its parent by a fixed joint is a `FixedFrame`
of the nearest "body" above it (the root or a revolute joint's child) at a constant
`body_T_frame`, and a revolute joint below such a frame starts from that body with the fixed
transforms composed into its `parent_T_child_zero`. Every URDF link keeps its name and its pose
in `link_poses`; only the angles are the revolute joints'.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lxml import etree

from fidex_graph.model.transforms import axis_angle_to_matrix, skew, transform_from_xyz_rpy, transform_points


class RobotModelError(ValueError):
    """The URDF cannot serve as a kinematic model."""


@dataclass(frozen=True)
class Joint:
    name: str
    parent: str  # parent body: the URDF parent link, or the body a fixed parent frame hangs from
    child: str  # child link name
    parent_T_child_zero: np.ndarray  # 4x4, child pose in `parent` at zero angle (m), fixed joints composed in
    axis: np.ndarray  # unit rotation axis in the child frame
    lower: float  # rad
    upper: float  # rad

    def parent_T_child(self, angle: float) -> np.ndarray:
        """Child pose (4x4) in the parent frame at joint angle `angle` (rad)."""
        out = self.parent_T_child_zero.copy()
        out[:3, :3] = self.parent_T_child_zero[:3, :3] @ axis_angle_to_matrix(self.axis, angle)
        return out


@dataclass(frozen=True)
class FixedFrame:
    """A link that a chain of fixed joints hangs from a body (the root or a revolute joint's child)."""

    name: str  # its URDF link name
    body: str  # the body it moves with
    body_T_frame: np.ndarray  # 4x4, its constant pose in that body (m)


@dataclass(frozen=True)
class Kinematics:
    """Forward kinematics at one set of angles, with what derivatives w.r.t. the angles need."""

    base_T_link: dict[str, np.ndarray]  # 4x4 pose of every link in the base frame (m)
    base_axes: np.ndarray  # (n, 3) each joint's axis in the base frame
    base_origins: np.ndarray  # (n, 3) each joint's rotation centre in the base frame (m)

    def point_jacobian(self, base_p: np.ndarray, depends: np.ndarray) -> np.ndarray:
        """d base_p / d angles (N, 3, n) for points (N, 3) whose links depend on joints `depends` (N, n)."""
        lever = base_p[:, None, :] - self.base_origins[None, :, :]
        jacobian = np.cross(self.base_axes[None, :, :], lever) * depends[:, :, None]
        return jacobian.transpose(0, 2, 1)

    def base_twists(self) -> np.ndarray:
        """(n, 6) each joint's unit twist in the base frame, gtsam order (rotation, translation)."""
        return np.concatenate([self.base_axes, np.cross(self.base_origins, self.base_axes)], axis=1)


@dataclass(frozen=True)
class _UrdfJoint:
    """A URDF <joint> as the kinematic model needs it."""

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray  # 4x4, the child's pose in the parent at zero angle (m)
    axis: np.ndarray  # (3,) in the child frame
    lower: float  # rad; -inf when the URDF gives none
    upper: float  # rad; +inf when the URDF gives none


def _read_urdf(path: Path) -> tuple[str, list[str], list[_UrdfJoint]]:
    """The robot's name, its links and its joints from a URDF, or RobotModelError with one line.

    Read with lxml here rather than yourdfpy, which imports trimesh and scipy (about a second, the
    most of an estimator's start: docs/reliability.md); yourdfpy reads the meshes (meshes.py), and
    tests check this reading against its forward kinematics. Strict XML, no entities, no network.
    """
    try:
        root = etree.parse(str(path), etree.XMLParser(resolve_entities=False, no_network=True)).getroot()
    except (OSError, etree.XMLSyntaxError) as err:
        raise RobotModelError(f"{path}: not a URDF (XML: {' '.join(str(err).split())})") from None
    if root.tag != "robot":
        raise RobotModelError(f"{path}: not a URDF (its root element is <{root.tag}>, not <robot>)")
    links = [_name(element, "link", path) for element in root.findall("link")]
    return root.get("name", path.stem), links, [_joint(element, path) for element in root.findall("joint")]


def _name(element, what: str, path: Path) -> str:
    name = element.get("name")
    if not name:
        raise RobotModelError(f"{path}: a <{what}> has no name")
    return name


def _joint(element, path: Path) -> _UrdfJoint:
    name = _name(element, "joint", path)
    where = f"{path}: joint {name!r}"

    def link_of(tag: str) -> str:
        child = element.find(tag)
        if child is None or not child.get("link"):
            raise RobotModelError(f"{where} has no <{tag} link=...>")
        return child.get("link")

    def numbers(tag: str, attribute: str, default: str) -> np.ndarray:
        child = element.find(tag)
        text = default if child is None else child.get(attribute, default)
        try:
            values = np.array([float(v) for v in text.split()])
        except ValueError:
            values = np.array([])
        if values.shape != (3,) or not np.all(np.isfinite(values)):
            raise RobotModelError(f"{where}: <{tag} {attribute}> must be three finite numbers, not {text!r}")
        return values

    def bound(attribute: str, unbounded: float) -> float:
        limit = element.find("limit")
        if limit is None or limit.get(attribute) is None:
            return unbounded
        try:
            return float(limit.get(attribute))
        except ValueError:
            raise RobotModelError(f"{where}: <limit {attribute}> is not a number") from None

    origin = transform_from_xyz_rpy(numbers("origin", "xyz", "0 0 0"), numbers("origin", "rpy", "0 0 0"))
    return _UrdfJoint(name, element.get("type", ""), link_of("parent"), link_of("child"), origin,
                      numbers("axis", "xyz", "1 0 0"), bound("lower", -np.inf), bound("upper", np.inf))


class RobotModel:
    """A tree of revolute joints rooted at one link, with fixed frames hung from its links; angles are
    indexed in `joints` order. `links` lists the root, each joint's child, then each fixed frame."""

    def __init__(self, name: str, root: str, joints: tuple[Joint, ...], frames: tuple[FixedFrame, ...] = ()):
        self.name = name
        self.root = root
        self.joints = joints
        self.frames = frames
        self.joint_names = tuple(j.name for j in joints)
        self.links = (root,) + tuple(j.child for j in joints) + tuple(f.name for f in frames)
        self.lower = np.array([j.lower for j in joints])
        self.upper = np.array([j.upper for j in joints])
        self._joint_of_child = {j.child: i for i, j in enumerate(joints)}
        self._body = {root: root} | {j.child: j.child for j in joints} | {f.name: f.body for f in frames}
        self._body_T = {f.name: f.body_T_frame for f in frames}
        self._path = {link: self._path_to(self._body[link]) for link in self.links}
        self._depends = {link: np.isin(np.arange(len(joints)), self._path[link]) for link in self.links}

    @classmethod
    def from_urdf(cls, path: Path) -> "RobotModel":
        path = Path(path)
        robot_name, links, urdf_joints = _read_urdf(path)
        by_child = {}
        for joint in urdf_joints:
            if joint.type not in ("revolute", "continuous", "fixed"):
                raise RobotModelError(f"{path}: joint {joint.name!r} is {joint.type}; only revolute and fixed "
                                      "joints are supported")
            if joint.child in by_child:
                raise RobotModelError(f"{path}: link {joint.child!r} has two parent joints")
            by_child[joint.child] = joint
        roots = [link for link in links if link not in by_child]
        if len(roots) != 1:
            raise RobotModelError(f"{path}: expected one root link, found {roots}")
        ordered, frontier = [], [roots[0]]
        while frontier:  # breadth-first, so every joint comes after its parent's joint
            parent = frontier.pop(0)
            for joint in urdf_joints:
                if joint.parent == parent:
                    ordered.append(joint)
                    frontier.append(joint.child)
        if not any(joint.type != "fixed" for joint in ordered):
            raise RobotModelError(f"{path}: no revolute joints")
        # Each link's body and its pose there: a fixed joint's child inherits its parent's body.
        body_of, body_T = {roots[0]: roots[0]}, {roots[0]: np.eye(4)}
        joints, frames = [], []
        for joint in ordered:
            origin = joint.origin
            if joint.type == "fixed":
                body_of[joint.child] = body_of[joint.parent]
                body_T[joint.child] = body_T[joint.parent] @ origin
                frames.append(FixedFrame(joint.child, body_of[joint.child], body_T[joint.child]))
                continue
            axis, lower, upper = joint.axis, joint.lower, joint.upper
            if np.linalg.norm(axis) < 1e-9:
                raise RobotModelError(f"{path}: joint {joint.name!r} needs a finite, non-zero axis")
            if np.isnan(lower) or np.isnan(upper) or not lower <= upper:
                raise RobotModelError(f"{path}: joint {joint.name!r} has limits {lower}..{upper}: lower must be <= upper")
            body_of[joint.child], body_T[joint.child] = joint.child, np.eye(4)
            joints.append(Joint(joint.name, body_of[joint.parent], joint.child, body_T[joint.parent] @ origin,
                                axis / np.linalg.norm(axis), lower, upper))
        return cls(robot_name, roots[0], tuple(joints), tuple(frames))

    def body_of(self, link: str) -> str:
        """The link `link` moves with: itself, or for a fixed frame the body it hangs from."""
        return self._body[link]

    def body_T_link(self, link: str) -> np.ndarray:
        """`link`'s constant pose (4x4, m) in `body_of(link)`: identity unless it is a fixed frame."""
        return self._body_T.get(link, np.eye(4))

    def _path_to(self, link: str) -> tuple[int, ...]:
        path = []
        while link in self._joint_of_child:
            index = self._joint_of_child[link]
            path.append(index)
            link = self.joints[index].parent
        return tuple(reversed(path))

    def joint_index(self, name: str) -> int:
        return self.joint_names.index(name)

    def joints_to(self, link: str) -> tuple[int, ...]:
        """Indices of the joints between the root and `link`, root first."""
        return self._path[link]

    def link_poses(self, angles: np.ndarray) -> dict[str, np.ndarray]:
        """base_T_link (4x4, m) for every link at joint angles (rad)."""
        poses = {self.root: np.eye(4)}
        for joint, angle in zip(self.joints, angles):
            poses[joint.child] = poses[joint.parent] @ joint.parent_T_child(angle)
        for frame in self.frames:
            poses[frame.name] = poses[frame.body] @ frame.body_T_frame
        return poses

    def batch_link_poses(self, angles: np.ndarray) -> dict[str, np.ndarray]:
        """base_T_link (S, 4, 4) for every link at S sets of joint angles (S, n): many IK starts at once."""
        count = len(angles)
        poses = {self.root: np.broadcast_to(np.eye(4), (count, 4, 4))}
        for j, joint in enumerate(self.joints):
            k = skew(joint.axis)
            sin, cos = np.sin(angles[:, j])[:, None, None], np.cos(angles[:, j])[:, None, None]
            turn = np.eye(3) + sin * k + (1 - cos) * (k @ k)
            parent_T_child = np.broadcast_to(joint.parent_T_child_zero, (count, 4, 4)).copy()
            parent_T_child[:, :3, :3] = joint.parent_T_child_zero[:3, :3] @ turn
            poses[joint.child] = poses[joint.parent] @ parent_T_child
        for frame in self.frames:
            poses[frame.name] = poses[frame.body] @ frame.body_T_frame
        return poses

    def within_limits(self, angles: np.ndarray) -> np.ndarray:
        """`angles` (rad) with each one outside its limits replaced by the same turn +-2 pi where
        that lies inside: a solve near the +-pi seam of a joint that reaches it can land on the
        far side, the same pose, just past the limit (the limits are soft in the graphs)."""
        angles = np.array(angles, float)
        for shift in (2 * np.pi, -2 * np.pi):
            outside = (angles < self.lower) | (angles > self.upper)
            moved = angles + shift
            angles = np.where(outside & (moved >= self.lower) & (moved <= self.upper), moved, angles)
        return angles

    def depends_on(self, link: str) -> np.ndarray:
        """(n,) bool: which joints move `link`."""
        return self._depends[link]

    def kinematics(self, angles: np.ndarray) -> Kinematics:
        poses = self.link_poses(angles)
        children = [poses[joint.child] for joint in self.joints]
        axes = np.array([pose[:3, :3] @ joint.axis for pose, joint in zip(children, self.joints)])
        origins = np.array([pose[:3, 3] for pose in children])
        return Kinematics(poses, axes, origins)

    def point_in_base(self, angles: np.ndarray, link: str, link_p: np.ndarray) -> np.ndarray:
        """A point (3,) fixed to `link`, in the base frame (m)."""
        return transform_points(self.link_poses(angles)[link], link_p[None, :])[0]

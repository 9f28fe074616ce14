"""What fidex knows about a robot beyond its URDF and its boards: robot.toml (docs/robot-toml.md).

The URDF gives kinematics and meshes, exoskeleton.toml the boards; robot.toml holds the rest
that code would otherwise hard-code per arm: which joint is the gripper, the end-effector point,
the servos' bus ids, the encoder-offset priors, the joint ranges the arm works in, where it
works (for simulated cameras), and how LeRobot's angles map to the URDF's. Values are SI: metres
and radians, in the URDF's frames.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fidex_graph.model.robot_model import RobotModel


class RobotFactsError(ValueError):
    """robot.toml is malformed or does not fit the robot's URDF."""


@dataclass(frozen=True)
class LeRobotJoint:
    """One joint's fixed map between LeRobot's angle and the URDF's: urdf = sign * lerobot + zero_rad.

    LeRobot's angle is its degrees-mode reading in radians, (present - mid) * 2 pi / 4095; for a
    joint LeRobot keeps in percent (the gripper) it is the present position LeRobot's percent stands
    for, put through the same formula."""

    sign: int  # +1: the servo counts along the URDF axis; -1: against it
    zero_rad: float  # the URDF angle (rad) where LeRobot reads 0

    def urdf_rad(self, lerobot_rad: float) -> float:
        return self.sign * lerobot_rad + self.zero_rad

    def lerobot_rad(self, urdf_rad: float) -> float:
        return self.sign * (urdf_rad - self.zero_rad)


@dataclass(frozen=True)
class FingerFacts:
    """How the jaws hold an object: a fixed finger on `link` and a moving one on the gripper joint's child."""

    link: str  # the link that carries the fixed finger, the gripper joint's parent
    approach: np.ndarray = field(repr=False)  # (3,) unit, link frame: the way the fingers point; grasps come in along it
    closing: np.ndarray = field(repr=False)  # (3,) unit, link frame, across approach: from the fixed finger to the other
    link_p_finger: np.ndarray = field(repr=False)  # (3,) m: on the fixed finger's inner face, where objects are held
    fingers_from_m: float  # m along approach from the link origin: the finger meshes are what lies beyond

    def link_p_grasp(self, width: float) -> np.ndarray:
        """Where the middle of an object `width` (m) across sits when the jaws hold it (link frame, m)."""
        return self.link_p_finger + self.closing * width / 2


@dataclass(frozen=True)
class RobotFacts:
    gripper_joint: str | None  # the jaw's joint: half-turn homing can leave it far off; None without one
    end_effector_link: str  # the link the end-effector point rides on
    link_p_end_effector: np.ndarray = field(repr=False)  # (3,) that point in the link (m)
    motor_ids: dict[str, int]  # joint name -> servo bus id (LeRobot's motor names are the joint names)
    offset_prior_sigma_rad: tuple[float, ...]  # per joint, model order: prior on each encoder offset (rad)
    working_lower_rad: np.ndarray = field(repr=False)  # (n,) joint ranges scenes are sampled from (rad),
    working_upper_rad: np.ndarray = field(repr=False)  # within the URDF limits
    base_front: np.ndarray = field(repr=False)  # (3,) unit, horizontal in the base: the side the arm works on
    base_p_workspace: np.ndarray = field(repr=False)  # (3,) m: the middle of its reach, where cameras look
    mounting_plane_z: float = 0.0  # base z (m) of the plane the base stands on (table or ceiling)
    lerobot_map: dict[str, LeRobotJoint] | None = None  # joint -> LeRobot's angle map; None: no LeRobot driver
    fingers: FingerFacts | None = None  # how the jaws hold objects; None: not measured for this arm


def load_robot_facts(path: Path, model: RobotModel) -> RobotFacts:
    """Read and check robot.toml against the robot's model; RobotFactsError naming the file and key."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError) as err:
        raise RobotFactsError(f"{path}: {err or type(err).__name__}") from None
    return parse_robot_facts(data, model, str(path))


def parse_robot_facts(data: dict, model: RobotModel, source: str = "robot.toml") -> RobotFacts:
    names = model.joint_names
    known = {"gripper_joint", "end_effector", "lerobot", "motors", "offset_prior_sigma_rad", "working_range_rad",
             "workspace", "fingers"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise RobotFactsError(f"{source}: unknown keys {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    gripper = data.get("gripper_joint")
    if gripper is not None and gripper not in names:
        raise RobotFactsError(f"{source}: gripper_joint {gripper!r} is not a joint ({', '.join(names)})")
    effector = _table(data, "end_effector", source)
    link = effector.get("link")
    if link not in model.links:
        raise RobotFactsError(f"{source}: end_effector.link {link!r} is not a link ({', '.join(model.links)})")
    point = _vector(effector.get("point"), f"{source}: end_effector.point")
    motors = _per_joint(data, "motors", names, source)
    if not all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 252 for v in motors.values()):
        raise RobotFactsError(f"{source}: motors must be servo bus ids, whole numbers 0..252")
    if len(set(motors.values())) != len(motors):
        raise RobotFactsError(f"{source}: two joints share a motor id")
    sigmas = _per_joint(data, "offset_prior_sigma_rad", names, source)
    if not all(_number(v) and v > 0 for v in sigmas.values()):
        raise RobotFactsError(f"{source}: offset_prior_sigma_rad must be positive numbers (rad)")
    ranges = _per_joint(data, "working_range_rad", names, source)
    lower, upper = model.lower.copy(), model.upper.copy()
    for i, name in enumerate(names):
        low_high = ranges[name]
        if not (isinstance(low_high, list) and len(low_high) == 2 and all(map(_number, low_high))
                and low_high[0] < low_high[1]):
            raise RobotFactsError(f"{source}: working_range_rad.{name} must be [lower, upper] (rad), lower < upper")
        lower[i], upper[i] = max(lower[i], low_high[0]), min(upper[i], low_high[1])
        if not lower[i] < upper[i]:
            raise RobotFactsError(f"{source}: working_range_rad.{name} lies outside the URDF's limits "
                                  f"{model.lower[i]:.4g}..{model.upper[i]:.4g} rad")
    workspace = _table(data, "workspace", source)
    front = _vector(workspace.get("front"), f"{source}: workspace.front")
    if abs(front[2]) > 1e-9 or not math.isclose(np.linalg.norm(front), 1.0, abs_tol=1e-6):
        raise RobotFactsError(f"{source}: workspace.front must be a horizontal unit vector (z = 0) in the base")
    centre = _vector(workspace.get("centre"), f"{source}: workspace.centre")
    plane = workspace.get("mounting_plane_z", 0.0)
    if not (_number(plane) and abs(plane) < 1):
        raise RobotFactsError(f"{source}: workspace.mounting_plane_z must be a height in metres, under 1 m")
    lerobot_map = _lerobot_map(data, names, source) if "lerobot" in data else None
    fingers = _fingers(data, model, gripper, source) if "fingers" in data else None
    return RobotFacts(gripper, link, point, {name: motors[name] for name in names},
                      tuple(float(sigmas[name]) for name in names), lower, upper, front, centre, float(plane),
                      lerobot_map, fingers)


def _fingers(data: dict, model: RobotModel, gripper: str | None, source: str) -> FingerFacts:
    table = _table(data, "fingers", source)
    if gripper is None:
        raise RobotFactsError(f"{source}: [fingers] needs gripper_joint: its child carries the moving finger")
    link = table.get("link")
    jaw_parent = model.joints[model.joint_index(gripper)].parent
    if link not in model.links or model.body_of(link) != jaw_parent:
        raise RobotFactsError(f"{source}: fingers.link {link!r} must be the link {gripper}'s jaw hangs from, "
                              f"{jaw_parent!r}")
    approach, closing = (_vector(table.get(key), f"{source}: fingers.{key}") for key in ("approach", "closing"))
    if not (math.isclose(np.linalg.norm(approach), 1.0, abs_tol=1e-6)
            and math.isclose(np.linalg.norm(closing), 1.0, abs_tol=1e-6) and abs(approach @ closing) < 1e-6):
        raise RobotFactsError(f"{source}: fingers.approach and fingers.closing must be unit vectors at right angles")
    depth = table.get("fingers_from")
    if not (_number(depth) and 0 < depth < 1):
        raise RobotFactsError(f"{source}: fingers.fingers_from must be a distance in metres, between 0 and 1")
    return FingerFacts(link, approach, closing, _vector(table.get("finger"), f"{source}: fingers.finger"),
                       float(depth))


def _lerobot_map(data: dict, names: tuple[str, ...], source: str) -> dict[str, LeRobotJoint]:
    table = _per_joint(data, "lerobot", names, source)
    out = {}
    for name in names:
        entry = table[name]
        if not (isinstance(entry, dict) and set(entry) == {"sign", "zero_rad"} and entry["sign"] in (1, -1)
                and not isinstance(entry["sign"], bool) and _number(entry["zero_rad"])
                and abs(entry["zero_rad"]) <= math.pi):
            raise RobotFactsError(f"{source}: lerobot.{name} must be {{sign = 1 or -1, zero_rad = a number "
                                  "within +-pi}")
        out[name] = LeRobotJoint(int(entry["sign"]), float(entry["zero_rad"]))
    return out


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _table(data: dict, key: str, source: str) -> dict:
    value = data.get(key)
    if not isinstance(value, dict):
        raise RobotFactsError(f"{source}: needs a [{key}] table")
    return value


def _per_joint(data: dict, key: str, names: tuple[str, ...], source: str) -> dict:
    """A [key] table with exactly one entry per joint."""
    table = _table(data, key, source)
    if set(table) != set(names):
        missing, extra = sorted(set(names) - set(table)), sorted(set(table) - set(names))
        raise RobotFactsError(f"{source}: [{key}] needs one entry per joint"
                              + (f"; missing {', '.join(missing)}" if missing else "")
                              + (f"; not joints: {', '.join(extra)}" if extra else ""))
    return table


def _vector(value, where: str) -> np.ndarray:
    if not (isinstance(value, list) and len(value) == 3 and all(map(_number, value))):
        raise RobotFactsError(f"{where} must be three finite numbers")
    return np.array(value, float)

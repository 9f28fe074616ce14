"""A top-down grasp planned as three joint poses: above the object, at it, and lifted.

The object's grasp frame (fidex_graph.model.objects.GraspSpec) placed by `base_T_object` becomes an
IK target through fidex_graph.model.grasping.grasp_target: the pre-grasp hovers `PRE_GRASP_M` back
along the approach with the jaw open, the grasp puts the fingers' holding point on the grasp frame,
and the lift raises it `LIFT_M` with the jaw squeezed. The grasp is solved first, from the arm's
pose, and the other two from it, all with the fingers the same way round, so the three stay on one
IK branch and the arm moves little between them. Every pose must
converge within the joint bounds the caller gives (the actuator's envelope, narrowed as it likes).
Metres and radians, link-side angles in RobotModel joint order, poses in the robot's base frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fidex_graph.model.grasping import GraspError, grasp_target
from fidex_graph.model.inverse_kinematics import IkResult, solve_ik
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robots import Robot

PRE_GRASP_M = 0.05  # back along the approach: the open fingers pass over the object's top edge
LIFT_M = 0.05  # the lift raises the held object this far
# The plan holds the object this far off the fixed finger, so the descent comes down clear of it and
# the closing jaw pushes the object onto the fixed finger (tests/test_sim_objects.py grasps so). It is
# the margin for the calibration's error toward that finger: at 4 mm a grasp 3.5 mm off came down on
# the puck's rim (`fidex bench --grasp`, 2026-12-25), and the open jaw leaves the puck 29 mm in all.
FINGER_CLEARANCE_M = 0.008
# SO-100 jaw angles measured in the simulation (tests/test_sim_objects.py): at 1.0 rad the tips stand
# ~85 mm apart, wide of the puck (56 mm) and the cube (40 mm); 0.3 rad is short of either object, so
# the servo stalls on the object and squeezes it instead of reaching its command.
OPEN_RAD = 1.0
SQUEEZE_RAD = 0.3


class UnreachableGraspError(ValueError):
    """No pose of the plan converges within the bounds; the message is one line for the user."""


# Slid further than this and further than SLIDE_SIGMAS of the estimate's own uncertainty, the object
# is not standing on the table (it sits on something) or the sight line is too flat to tell: the
# estimate stands as it is. The sigmas matter for a fresh estimate from one small board, 5-20 mm
# uncertain in its first frames (tests/test_grasp.py, seed 5).
MAX_SLIDE_M = 0.03
SLIDE_SIGMAS = 3.0


def on_the_table(spec: ObjectSpec, base_T_object: np.ndarray, base_p_camera: np.ndarray, table_z: float,
                 translation_sigmas: np.ndarray | None = None) -> np.ndarray:
    """base_T_object (4x4, m) moved along the camera's line of sight (from `base_p_camera`, m) to where
    the object's centre is when it stands on the plane z = `table_z` (m): a small board's pose is least
    certain along the sight, since only its apparent size tells the distance (FACTS.md: the detector
    shrinks markers by ~1 px). Unchanged when that moves it more than MAX_SLIDE_M and more than
    SLIDE_SIGMAS of the estimate's largest translation sigma (`translation_sigmas`: (3,) m, 1 sigma,
    as the estimator reports them)."""
    base_p_centre = base_T_object[:3, 3]
    sight = base_p_centre - base_p_camera
    out = np.array(base_T_object, float)
    if abs(sight[2]) < 1e-9:
        return out
    along = (table_z + spec.shape.height / 2 - base_p_camera[2]) / sight[2]
    slid = base_p_camera + along * sight
    # the largest sigma bounds the one along the sight in any frame (an upright pose's is not the seen one's)
    allowed = MAX_SLIDE_M if translation_sigmas is None else max(MAX_SLIDE_M, SLIDE_SIGMAS * max(translation_sigmas))
    if np.linalg.norm(slid - base_p_centre) <= allowed:
        out[:3, 3] = slid
    return out


def levelled(base_T_grasp: np.ndarray) -> np.ndarray:
    """The grasp frame (4x4, m) turned to approach straight down (its z up) about the same yaw: a
    top-down grasp of an object standing upright keeps its position and turn and drops the estimate's
    tilt, which one small board leaves uncertain (the estimator flags an ambiguous tilt). The yaw is
    the frame's x's, or, where x leans steeply, its y's (x = y × z)."""
    up = np.array([0.0, 0.0, 1.0])
    x = base_T_grasp[:3, 0] * (1.0, 1.0, 0.0)
    if np.linalg.norm(x) < 0.5:
        x = np.cross(base_T_grasp[:3, 1], up)
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.column_stack([x, np.cross(up, x), up])
    out[:3, 3] = base_T_grasp[:3, 3]
    return out


def upright(spec: ObjectSpec, base_T_object: np.ndarray, seen_boards: Sequence[str] = ()) -> np.ndarray:
    """base_T_object (4x4, m) of an object standing upright (its z up) at `levelled`'s yaw, turned
    about the centre of the boards seen (`seen_boards` by name; all its boards when none is named):
    what a small board pins down is its centre, while its tilt can be two-fold (the estimator's
    "ambiguous tilt"): one branch held the puck 73 degrees over, its centre 15 mm off and its top
    board's centre 0.5 mm from the right branch's (tests/test_grasp.py, seed 5, under load)."""
    boards = [b for b in spec.boards if b.name in seen_boards] or list(spec.boards)
    object_p_boards = np.mean([b.link_T_board[:3, 3] for b in boards], axis=0)
    base_T_object = np.asarray(base_T_object, float)
    base_p_boards = base_T_object[:3, :3] @ object_p_boards + base_T_object[:3, 3]
    out = levelled(base_T_object)
    out[:3, 3] = base_p_boards - out[:3, :3] @ object_p_boards
    return out


@dataclass(frozen=True)
class GraspPlan:
    object_name: str
    base_T_grasp: np.ndarray = field(repr=False)  # 4x4 (m): the levelled grasp frame in the base frame
    width_m: float  # the width planned for: the object's plus FINGER_CLEARANCE_M on each side
    pre_grasp: np.ndarray = field(repr=False)  # (n,) rad: above the object, jaw open
    grasp: np.ndarray = field(repr=False)  # (n,) rad: the fingers around the object, jaw open
    lift: np.ndarray = field(repr=False)  # (n,) rad: raised LIFT_M, jaw at SQUEEZE_RAD

    def poses(self) -> dict[str, np.ndarray]:
        """The plan's poses by name, in the order the arm takes them."""
        return {"pre_grasp": self.pre_grasp, "grasp": self.grasp, "lift": self.lift}


def plan_grasp(robot: Robot, spec: ObjectSpec, base_T_object: np.ndarray, start: np.ndarray, lower: np.ndarray,
               upper: np.ndarray, rng: np.random.Generator) -> GraspPlan:
    """The pre-grasp, grasp and lift poses (rad) for `spec` standing at `base_T_object` (4x4, m), the IK
    starting from `start` (rad), every joint within [lower, upper] (rad, link frame). Raises
    UnreachableGraspError naming the first pose that does not converge, and GraspError (grasping) for
    a robot without fingers."""
    jaw = robot.model.joint_index(robot.facts.gripper_joint)
    for label, angle in (("open", OPEN_RAD), ("squeeze", SQUEEZE_RAD)):
        if not lower[jaw] <= angle <= upper[jaw]:
            raise UnreachableGraspError(f"the jaw's {label} angle {angle:.2f} rad lies outside its bounds "
                                        f"{lower[jaw]:.2f}..{upper[jaw]:.2f} rad")
    fingers = robot.facts.fingers
    if fingers is None:
        raise GraspError(f"robot {robot.name} cannot grasp: its robot.toml has no [fingers] table")
    base_T_grasp = levelled(np.asarray(base_T_object, float) @ spec.grasp.object_T_grasp)
    width = spec.grasp.width + 2 * FINGER_CLEARANCE_M
    opened = np.array(start, float)
    opened[jaw] = OPEN_RAD
    misses = []
    # Either way round, but one way for all three poses: flipping between them would turn the wrist half
    # a turn next to the object. The grasp first, from the arm's pose; the others from the grasp, so the
    # descent and the lift are short moves on its IK branch.
    for flipped in (False, True):
        def solve(initial: np.ndarray, standoff_m: float) -> IkResult:
            target = grasp_target(fingers, base_T_grasp, width, standoff_m=standoff_m, flipped=flipped)
            return solve_ik(robot.model, target, initial, rng=rng, lower=lower, upper=upper)

        grasp = solve(opened, 0.0)
        poses = {"grasp": grasp}
        if grasp.converged:
            poses["pre-grasp"] = solve(grasp.angles, PRE_GRASP_M)
            poses["lift"] = solve(grasp.angles, LIFT_M)
        missed = next(((label, result) for label, result in poses.items() if not result.converged), None)
        if missed is None:
            lift = poses["lift"].angles
            lift[jaw] = SQUEEZE_RAD
            return GraspPlan(spec.name, base_T_grasp, width, poses["pre-grasp"].angles, grasp.angles, lift)
        misses.append(missed)
    label, result = min(misses, key=lambda miss: miss[1].position_error_m)
    where = ", ".join(f"{v * 1000:.0f}" for v in base_T_grasp[:3, 3])
    raise UnreachableGraspError(
        f"object {spec.name} at ({where}) mm is out of reach: the {label} pose of a top-down grasp ends "
        f"{result.position_error_m * 1000:.1f} mm and {np.degrees(result.direction_error_rad):.1f} deg off "
        "within the joint bounds")

"""Where the arm must be to hold an object: an object's grasp frame as an inverse-kinematics target.

An object's grasp frame (fidex_graph.model.objects.GraspSpec) says the gripper comes in along the
frame's -z with its jaws closing along its x; the robot's fingers (robot.toml [fingers]) say which way
its fingers point, which way they close and where between them an object of a given width sits.
A grasp puts that point on the grasp frame's origin, the fingers along its -z and their closing line
along its x, either way round. Metres and radians, poses in the robot's base frame.
"""

from __future__ import annotations

import numpy as np

from fidex_graph.model.inverse_kinematics import IkResult, IkTarget, solve_ik
from fidex_graph.model.robot_facts import FingerFacts
from fidex_graph.model.robots import Robot


class GraspError(ValueError):
    """The robot cannot grasp: robot.toml does not say where its fingers are."""


def grasp_target(fingers: FingerFacts, base_T_grasp: np.ndarray, width: float, *, standoff_m: float = 0.0,
                 flipped: bool = False) -> IkTarget:
    """The IK target that holds an object `width` (m) across at `base_T_grasp` (4x4, m), or hovers
    `standoff_m` (m) back from it along the approach; `flipped` turns the fingers half a turn about it."""
    approach = -base_T_grasp[:3, 2]
    closing = base_T_grasp[:3, 0] * (-1.0 if flipped else 1.0)
    return IkTarget(fingers.link, fingers.link_p_grasp(width), base_T_grasp[:3, 3] - standoff_m * approach,
                    ((fingers.approach, approach), (fingers.closing, closing)))


def solve_grasp(robot: Robot, base_T_grasp: np.ndarray, width: float, initial: np.ndarray, *,
                rng: np.random.Generator | None = None, standoff_m: float = 0.0, **options) -> IkResult:
    """Joint angles (rad) for grasp_target, whichever way round converges (the unflipped first), else
    the closer of the two; `options` go to solve_ik (restarts, limits, tolerances)."""
    fingers = robot.facts.fingers
    if fingers is None:
        raise GraspError(f"robot {robot.name} cannot grasp: its robot.toml has no [fingers] table")
    best = None
    for flipped in (False, True):
        target = grasp_target(fingers, base_T_grasp, width, standoff_m=standoff_m, flipped=flipped)
        result = solve_ik(robot.model, target, initial, rng=rng, **options)
        if result.converged:
            return result
        if best is None or result.position_error_m < best.position_error_m:
            best = result
    return best

"""Starting points for the per-frame solve that do not depend on luck.

From zeros a least-squares fit falls into a wrong minimum on many scenes (FACTS.md). Instead
the chain is built link by link from the boards' PnP poses: each joint angle is the rotation
about its known axis that best carries the parent's pose onto the child's observed pose,
which also decides between the two mirror-image IPPE solutions of every small board.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.board_observation import BoardObservation, PoseHypothesis
from fidex_graph.robot_model import RobotModel
from fidex_graph.transforms import axis_angle_to_matrix, best_angle_about_axis, invert, rotation_angle

# Relative weight of a position mismatch against a rotation mismatch (m per rad).
POSITION_SCALE_M = 0.02
# Below this lever arm an unseen link's angle cannot be read off its child's position (m).
MIN_LEVER_M = 0.005


@dataclass(frozen=True)
class InitialGuess:
    base_T_camera: np.ndarray  # 4x4 (m)
    angles: np.ndarray  # (n,) rad
    cost: float  # summed link mismatch, lower is more consistent
    label: str  # where it came from, for logs


def link_hypotheses(observations: list[tuple[BoardObservation, list[PoseHypothesis]]]
                    ) -> dict[str, list[np.ndarray]]:
    """camera_T_link candidates per link, from the link's board with the most detected markers."""
    out: dict[str, tuple[int, list[np.ndarray]]] = {}
    for observation, hypotheses in observations:
        board = observation.board
        if board.link not in out or len(observation.marker_ids) > out[board.link][0]:
            board_T_link = invert(board.link_T_board)
            out[board.link] = (len(observation.marker_ids), [h.camera_T_board @ board_T_link for h in hypotheses])
    return {link: candidates for link, (_, candidates) in out.items()}


def kinematic_guesses(model: RobotModel, observed: dict[str, list[np.ndarray]],
                      prior_angles: np.ndarray) -> list[InitialGuess]:
    """One guess per pose hypothesis of the anchor link, most consistent first.

    The anchor is the base when its board is seen, else the seen link nearest the base, placed
    with `prior_angles` for the joints above it (encoders, or a neutral pose).
    """
    if not observed:
        return []
    anchor = min(observed, key=lambda link: len(model.joints_to(link)))
    guesses = []
    for index, camera_T_anchor in enumerate(observed[anchor]):
        angles = prior_angles.copy()
        camera_T_base = camera_T_anchor @ invert(model.link_poses(angles)[anchor])
        cost = _fit_chain(model, observed, camera_T_base, angles, skip=set(model.joints_to(anchor)))
        guesses.append(InitialGuess(invert(camera_T_base), angles, cost, f"kinematic[{anchor}:{index}]"))
    return sorted(guesses, key=lambda g: g.cost)


def _fit_chain(model: RobotModel, observed, camera_T_base, angles, skip: set[int]) -> float:
    """Set, in place, every joint angle the observed links determine; return the total mismatch."""
    total = 0.0
    for j, joint in enumerate(model.joints):
        if j in skip:
            continue
        camera_T_parent = camera_T_base @ model.link_poses(angles)[joint.parent]
        if joint.child in observed:
            angles[j], cost = _best_child_angle(model, j, camera_T_parent, observed[joint.child])
            total += cost
            continue
        grandchildren = [k for k, other in enumerate(model.joints) if other.parent == joint.child
                         and other.child in observed]
        if grandchildren:
            k = grandchildren[0]
            angle, child_angle, cost = _bridge_gap(model, j, k, camera_T_parent, observed[model.joints[k].child])
            if np.isfinite(cost):
                angles[j], angles[k] = angle, child_angle
                skip.add(k)
                total += cost
    return total


def _joint_pose(model: RobotModel, j: int, angle: float) -> np.ndarray:
    joint = model.joints[j]
    rotation = np.eye(4)
    rotation[:3, :3] = axis_angle_to_matrix(joint.axis, angle)
    return joint.parent_T_child_zero @ rotation


def _best_child_angle(model, j, camera_T_parent, candidates) -> tuple[float, float]:
    """The angle of joint j that best matches one of the child's observed poses."""
    joint = model.joints[j]
    camera_T_zero = camera_T_parent @ joint.parent_T_child_zero
    best = (0.0, np.inf)
    for camera_T_child in candidates:
        relative = invert(camera_T_zero) @ camera_T_child
        angle = float(np.clip(best_angle_about_axis(joint.axis, relative[:3, :3]), joint.lower, joint.upper))
        cost = _mismatch(camera_T_parent @ _joint_pose(model, j, angle), camera_T_child)
        if cost < best[1]:
            best = (angle, cost)
    return best


def _bridge_gap(model, j, k, camera_T_parent, candidates) -> tuple[float, float, float]:
    """Joint j's link is unseen but joint k's child is seen.

    Joint k turns about its child's origin, so that origin moves with joint j alone: j's angle
    swings the lever from j's axis to it onto the observed origin (closed form), then k's angle
    follows from the rotation as for any seen link.
    """
    joint = model.joints[j]
    camera_T_zero = camera_T_parent @ joint.parent_T_child_zero
    lever = model.joints[k].parent_T_child_zero[:3, 3]
    axis = joint.axis
    swing = lever - axis * (axis @ lever)
    best = (0.0, 0.0, np.inf)
    if np.linalg.norm(swing) < MIN_LEVER_M:
        return best
    for camera_T_child in candidates:
        target = (invert(camera_T_zero) @ camera_T_child)[:3, 3]
        angle = float(np.arctan2(target @ np.cross(axis, lever), target @ swing))
        angle = float(np.clip(angle, joint.lower, joint.upper))
        camera_T_mid = camera_T_parent @ _joint_pose(model, j, angle)
        child_angle, cost = _best_child_angle(model, k, camera_T_mid, [camera_T_child])
        if cost < best[2]:
            best = (angle, child_angle, cost)
    return best


def _mismatch(camera_T_predicted: np.ndarray, camera_T_observed: np.ndarray) -> float:
    difference = invert(camera_T_predicted) @ camera_T_observed
    return rotation_angle(difference[:3, :3]) + np.linalg.norm(difference[:3, 3]) / POSITION_SCALE_M

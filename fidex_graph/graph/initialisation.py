"""Starting points for the per-frame solve that do not depend on luck.

From zeros a least-squares fit falls into a wrong minimum on many scenes (FACTS.md). Instead
the chain is built link by link from the boards' PnP poses: each joint angle is the rotation
about its known axis that best carries the parent's pose onto the child's observed pose,
which also decides between the two mirror-image IPPE solutions of every small board.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.vision.board_observation import BoardObservation, PoseHypothesis
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.model.transforms import best_angle_about_axis, invert, rotation_angle

# Boards with fewer markers than this place no link by PnP.
MIN_PNP_MARKERS = 2
# Boards with fewer markers than this also get a grid search on their own corners.
WEAK_BOARD_MARKERS = 3
# Joints a weakly seen board sets by grid search, and grid points per joint.
WEAK_GRID_JOINTS = 2
WEAK_GRID_SIZE = 48
# A second IPPE pose whose corner RMS exceeds ratio * best + slack is ruled out.
AMBIGUOUS_RMS_RATIO = 2.0
AMBIGUOUS_RMS_SLACK_PX = 0.2
# Relative weight of a position mismatch against a rotation mismatch (m per rad).
POSITION_SCALE_M = 0.02
# Where each joint of an unseen run starts its IK, as fractions of its range.
GAP_START_FRACTIONS = (0.05, 0.35, 0.65, 0.95)
# IK fits of an unseen run of links within this mismatch of the best are kept as other branches.
BRANCH_COST_MARGIN = 0.1
BRANCH_SEPARATION_RAD = 0.05
MAX_BRANCHES = 2  # other branches kept per run, each costs a full solve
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
    """camera_T_link candidates per link, from the link's board with the most detected markers.

    The second IPPE solution stays a candidate only while the corners do not rule it out. A
    board with fewer than MIN_PNP_MARKERS markers gives no candidate: one small square's pose is
    too ill-determined to place a link (see place_weak_boards).
    """
    out: dict[str, tuple[int, list[np.ndarray]]] = {}
    for observation, hypotheses in observations:
        board = observation.board
        if len(observation.marker_ids) < MIN_PNP_MARKERS:
            continue
        if board.link not in out or len(observation.marker_ids) > out[board.link][0]:
            board_T_link = invert(board.link_T_board)
            plausible = [h for h in hypotheses if h.rms_px <= AMBIGUOUS_RMS_RATIO * hypotheses[0].rms_px
                         + AMBIGUOUS_RMS_SLACK_PX]
            out[board.link] = (len(observation.marker_ids), [h.camera_T_board @ board_T_link for h in plausible])
    return {link: candidates for link, (_, candidates) in out.items()}


def kinematic_guesses(model: RobotModel, observed: dict[str, list[np.ndarray]], prior_angles: np.ndarray,
                      weak: list[BoardObservation], camera_matrix: np.ndarray) -> list[InitialGuess]:
    """One guess per pose hypothesis of the anchor link, most consistent first.

    The anchor is the base when its board is seen, else the seen link nearest the base, placed
    with `prior_angles` for the joints above it (encoders, or a neutral pose). Boards on links
    with no PnP candidate (`weak`) then set the joints just above them by a grid search.
    """
    if not observed:
        return []
    anchor = min(observed, key=lambda link: len(model.joints_to(link)))
    guesses, branches = [], []
    for index, camera_T_anchor in enumerate(observed[anchor]):
        angles = prior_angles.copy()
        camera_T_base = camera_T_anchor @ invert(model.link_poses(angles)[anchor])
        alternatives: list[tuple[list[int], np.ndarray]] = []
        cost = _fit_chain(model, observed, camera_T_base, angles, set(model.joints_to(anchor)), alternatives)
        place_weak_boards(model, weak, camera_T_base, camera_matrix, angles, set(model.joints_to(anchor)))
        guesses.append(InitialGuess(invert(camera_T_base), angles, cost, f"kinematic[{anchor}:{index}]"))
        for gap, gap_angles in alternatives:
            branch = angles.copy()
            branch[gap] = gap_angles
            branches.append(InitialGuess(invert(camera_T_base), branch, cost, f"branch[{anchor}:{index}]"))
    return sorted(guesses, key=lambda g: g.cost) + branches


def _fit_chain(model: RobotModel, observed, camera_T_base, angles, skip: set[int], alternatives: list) -> float:
    """Set, in place, every joint angle the observed links determine; return the total mismatch.

    Other kinematic branches that fit a run of unseen links about as well are appended to
    `alternatives` as (joint indices, their angles).
    """
    total = 0.0
    camera_T = {model.root: camera_T_base}  # links placed so far; joints come after their parents
    for j, joint in enumerate(model.joints):
        camera_T_parent = camera_T[joint.parent]
        if j not in skip:
            total += _fit_joint(model, j, observed, camera_T_base, camera_T_parent, angles, skip, alternatives)
        camera_T[joint.child] = camera_T_parent @ joint.parent_T_child(angles[j])
    return total


def _fit_joint(model, j, observed, camera_T_base, camera_T_parent, angles, skip, alternatives) -> float:
    """Fit joint j (and the run of unseen links it starts, if any); returns the mismatch."""
    joint = model.joints[j]
    if joint.child in observed:
        angles[j], cost = _best_child_angle(model, j, camera_T_parent, observed[joint.child])
        skip.add(j)
        return cost
    gap = _gap_to_next_seen(model, j, observed)
    if not gap:
        return 0.0
    target = model.joints[gap[-1]].child
    if len(gap) == 2:
        angle, child_angle, cost = _bridge_gap(model, j, gap[1], camera_T_parent, observed[target])
        if np.isfinite(cost):
            angles[j], angles[gap[1]] = angle, child_angle
    else:
        cost = _solve_gap(model, list(gap), target, camera_T_base, angles, observed[target], alternatives)
    if not np.isfinite(cost):
        return 0.0
    skip.update(gap)
    return cost


def _gap_to_next_seen(model: RobotModel, j: int, observed) -> tuple[int, ...]:
    """Joints from j to the nearest seen link downstream of j (empty if none is seen)."""
    below = [link for link in observed if j in model.joints_to(link)]
    if not below:
        return ()
    path = model.joints_to(min(below, key=lambda link: len(model.joints_to(link))))
    return path[path.index(j):]


def _solve_gap(model: RobotModel, gap: list[int], target: str, camera_T_base, angles, candidates,
               alternatives: list) -> float:
    """Several unseen links in a row, then a seen one: inverse kinematics in two steps.

    The seen link's origin moves with every gap joint but the last (that one turns about the
    origin), so Newton on the origin's position over those joints comes first, from a grid over
    their range so that every branch (elbow up or down, pan flipped) is reached; the last angle
    then follows from the rotation in closed form. Keeps the best fit, in place; distinct fits
    nearly as good go to `alternatives`, since one link's pose can fit two branches.
    """
    base_T_camera = invert(camera_T_base)
    lead, last = gap[:-1], gap[-1]
    lower, upper = np.maximum(model.lower[lead], -np.pi), np.minimum(model.upper[lead], np.pi)
    grid = np.array(np.meshgrid(*[GAP_START_FRACTIONS] * len(lead), indexing="ij")).reshape(len(lead), -1).T
    starts = np.tile(angles, (len(grid), 1))
    starts[:, lead] = lower + grid * (upper - lower)
    fits = []
    for camera_T_target in candidates:
        base_p_target = (base_T_camera @ camera_T_target)[:3, 3]
        reached = _reach_all(model, lead, model.joints[last].child, base_p_target, starts.copy())
        for trial in _distinct(reached, lead):
            camera_T_parent = camera_T_base @ model.link_poses(trial)[model.joints[last].parent]
            trial[last], cost = _best_child_angle(model, last, camera_T_parent, [camera_T_target])
            fits.append((cost, trial[gap]))
    if not fits:
        return np.inf
    fits.sort(key=lambda fit: fit[0])
    best_cost, best = fits[0]
    angles[gap] = best
    kept = [best]
    for cost, gap_angles in fits[1:]:
        if len(kept) > MAX_BRANCHES:
            break
        if cost < best_cost + BRANCH_COST_MARGIN and all(np.max(np.abs(gap_angles - k)) > BRANCH_SEPARATION_RAD
                                                          for k in kept):
            kept.append(gap_angles)
            alternatives.append((gap, gap_angles))
    return best_cost


def _reach_all(model: RobotModel, joints: list[int], link: str, base_p_goal: np.ndarray, angles: np.ndarray,
               iterations: int = 25, tolerance_m: float = 2e-3) -> np.ndarray:
    """Damped Newton on `link`'s origin over `joints` from every row of `angles` (S, n) at once.

    Returns the rows that got within `tolerance_m` of the closest approach: when the goal
    itself is out of reach (a PnP pose scaled by a wrong focal length) the nearest fits still
    carry the branch structure.
    """
    lower, upper = model.lower[joints], model.upper[joints]
    for _ in range(iterations):
        poses = model.batch_link_poses(angles)
        position = poses[link][:, :3, 3]
        error = base_p_goal - position
        children = [poses[model.joints[j].child] for j in joints]
        axes = np.stack([pose[:, :3, :3] @ model.joints[j].axis for pose, j in zip(children, joints)], axis=1)
        origins = np.stack([pose[:, :3, 3] for pose in children], axis=1)
        jacobian = np.cross(axes, position[:, None, :] - origins).transpose(0, 2, 1)  # (S, 3, m)
        normal = jacobian.transpose(0, 2, 1) @ jacobian + 1e-4 * np.eye(len(joints))
        step = np.linalg.solve(normal, (jacobian.transpose(0, 2, 1) @ error[:, :, None]))[:, :, 0]
        angles[:, joints] = np.clip(angles[:, joints] + np.clip(step, -0.5, 0.5), lower, upper)
    final = np.linalg.norm(base_p_goal - model.batch_link_poses(angles)[link][:, :3, 3], axis=1)
    return angles[final < final.min() + tolerance_m]


def _distinct(rows: np.ndarray, joints: list[int]) -> list[np.ndarray]:
    """The rows, in order, that differ from every row kept before them by more than
    BRANCH_SEPARATION_RAD in some joint of `joints`."""
    out: list[np.ndarray] = []
    kept = np.empty((0, len(joints)))  # the kept rows' `joints`, for one comparison against them all
    for row in rows:
        if np.all(np.max(np.abs(kept - row[joints]), axis=1, initial=0.0) > BRANCH_SEPARATION_RAD):
            out.append(row.copy())
            kept = np.vstack([kept, row[joints]])
    return out


def _best_child_angle(model, j, camera_T_parent, candidates) -> tuple[float, float]:
    """The angle of joint j that best matches one of the child's observed poses."""
    joint = model.joints[j]
    camera_T_zero = camera_T_parent @ joint.parent_T_child_zero
    best = (0.0, np.inf)
    for camera_T_child in candidates:
        relative = invert(camera_T_zero) @ camera_T_child
        angle = into_limits(best_angle_about_axis(joint.axis, relative[:3, :3]), joint.lower, joint.upper)
        cost = pose_mismatch(camera_T_parent @ model.joints[j].parent_T_child(angle), camera_T_child)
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
        angle = into_limits(angle, joint.lower, joint.upper)
        camera_T_mid = camera_T_parent @ model.joints[j].parent_T_child(angle)
        child_angle, cost = _best_child_angle(model, k, camera_T_mid, [camera_T_child])
        if cost < best[2]:
            best = (angle, child_angle, cost)
    return best


def place_weak_boards(model: RobotModel, weak: list[BoardObservation], camera_T_base: np.ndarray,
                      camera_matrix: np.ndarray, angles: np.ndarray, settled: set[int]) -> None:
    """Set the (at most two) joints nearest each weakly seen board by a grid search.

    The grid minimises the board's own corner reprojection error over those joints' ranges,
    all configurations in one batched forward kinematics. Joints the anchor placed stay; joints
    a small board's shaky PnP pose placed are kept only if the grid fits no better.
    """
    for observation in weak:
        free = [j for j in model.joints_to(observation.board.link) if j not in settled][-WEAK_GRID_JOINTS:]
        if not free:
            continue
        axes = [np.linspace(max(model.lower[j], -np.pi), min(model.upper[j], np.pi), WEAK_GRID_SIZE) for j in free]
        grid = np.array(np.meshgrid(*axes, indexing="ij")).reshape(len(free), -1).T
        grid = np.vstack([grid, angles[free]])  # the current angles compete too
        trials = np.tile(angles, (len(grid), 1))
        trials[:, free] = grid
        base_T_link = model.batch_link_poses(trials)[observation.board.link]
        camera_T_board = camera_T_base @ base_T_link @ observation.board.link_T_board
        board_p = observation.board_p.reshape(-1, 3)
        camera_p = board_p @ camera_T_board[:, :3, :3].transpose(0, 2, 1) + camera_T_board[:, None, :3, 3]
        depth = np.maximum(camera_p[..., 2:3], 1e-6)
        pixels = camera_p[..., :2] / depth * camera_matrix[[0, 1], [0, 1]] + camera_matrix[:2, 2]
        error = np.sum((pixels - observation.pixels.reshape(-1, 2)) ** 2, axis=(1, 2))
        error[np.any(camera_p[..., 2] <= 0, axis=1)] = np.inf
        angles[free] = grid[int(np.argmin(error))]


def into_limits(angle: float, lower: float, upper: float) -> float:
    """The turn equivalent to `angle` (rad) that lies within [lower, upper], else the nearest limit.

    Closed forms answer in (-pi, pi]; a joint whose range reaches past pi (the SO-100's
    shoulder_lift goes to -3.55 rad) needs the other representative.
    """
    for candidate in (angle, angle - 2 * np.pi, angle + 2 * np.pi):
        if lower <= candidate <= upper:
            return float(candidate)
    distances = [min(abs(c - lower), abs(c - upper)) for c in (angle, angle - 2 * np.pi, angle + 2 * np.pi)]
    nearest = (angle, angle - 2 * np.pi, angle + 2 * np.pi)[int(np.argmin(distances))]
    return float(np.clip(nearest, lower, upper))


def pose_mismatch(camera_T_predicted: np.ndarray, camera_T_observed: np.ndarray) -> float:
    """Rotation angle (rad) plus translation over POSITION_SCALE_M between two poses."""
    difference = invert(camera_T_predicted) @ camera_T_observed
    return rotation_angle(difference[:3, :3]) + np.linalg.norm(difference[:3, 3]) / POSITION_SCALE_M

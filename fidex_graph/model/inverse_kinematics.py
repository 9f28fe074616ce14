"""Numerical inverse kinematics on a RobotModel: a point on a link to a place, link axes along directions.

The target is a point fixed to one link (for a grasp: the point between the jaws, in the jaw's
parent link) to be brought to a position in the base frame, and any number of unit axes of that
link to be turned along directions in the base frame (for a top-down grasp: the approach axis
straight down, and perhaps the jaws' closing axis along the object's). Only the joints that move
the link are changed; the others keep their starting angles.

The solver is Levenberg-Marquardt (damped least squares with an adaptive damping) on the stacked
residual [point - target; (R axis - direction) * DIRECTION_WEIGHT_M], projected into the joint
limits: a joint at a limit that the step would push past is frozen for that step. Each start runs
to convergence or MAX_ITERATIONS; with an rng, starts drawn within the limits follow the given one
until one converges. Metres and radians; angles in RobotModel joint order.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fidex_graph.model.robot_model import RobotModel
from fidex_graph.model.transforms import transform_points

# A direction's error (a chord of the unit sphere, ~ the angle in rad) counts as this many metres: an
# axis 0.01 rad off weighs as much as the point 1 mm off, about what a 10 cm gripper makes of it.
DIRECTION_WEIGHT_M = 0.1
# What counts as reached. The SO-100 URDF's axes are a few microradians off square (its shoulder_pan
# turns about an axis 4e-6 rad off vertical: rpy 1.5708005673 against 1.57079 elsewhere), so an exactly
# vertical approach is out of reach by up to ~5e-6 rad, depending on the pan.
POSITION_TOLERANCE_M = 1e-6
DIRECTION_TOLERANCE_RAD = 1e-5
# A start descends until it is this close (or stops improving), whatever the tolerances: the best it can do.
EXACT_M, EXACT_RAD = 1e-12, 1e-10
MAX_ITERATIONS = 200
INITIAL_DAMPING = 1e-3  # Levenberg-Marquardt's lambda, scaling the diagonal of J^T J (Marquardt's form)
MIN_DAMPING, MAX_DAMPING = 1e-12, 1e6
REGULARISATION_M2 = 1e-12  # keeps the normal equations solvable where a joint momentarily moves nothing
MAX_STEP_RAD = 0.3  # the largest joint step: far from the target, full Gauss-Newton steps slam joints into limits
# A start that lowers its cost by less than this fraction STALL_STEPS times running sits in a local minimum
# (often at a limit): better spent on another start.
STALL_FRACTION, STALL_STEPS = 1e-3, 4
DEFAULT_RESTARTS = 16
CANDIDATE_STARTS = 512  # random poses scored at once; restarts begin at the closest of them


class InverseKinematicsError(ValueError):
    """A target that names no link, or axes that are not unit vectors."""


@dataclass(frozen=True)
class IkTarget:
    link: str  # the link (or fixed frame) the point and the axes are fixed to
    link_p_point: np.ndarray = field(repr=False)  # (3,) the point, in the link frame (m)
    base_p_target: np.ndarray = field(repr=False)  # (3,) where it is to be, in the base frame (m)
    # Pairs (link axis, base direction), each a unit (3,): the link's axis is to point along the direction.
    alignments: tuple[tuple[np.ndarray, np.ndarray], ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "link_p_point", _vector(self.link_p_point, "link_p_point"))
        object.__setattr__(self, "base_p_target", _vector(self.base_p_target, "base_p_target"))
        pairs = tuple((_unit(axis, "a link axis"), _unit(direction, "a base direction"))
                      for axis, direction in self.alignments)
        object.__setattr__(self, "alignments", pairs)


@dataclass(frozen=True)
class IkResult:
    angles: np.ndarray = field(repr=False)  # (n,) rad, within the limits
    converged: bool  # both errors within the solve's tolerances
    position_error_m: float  # distance of the point from the target (m)
    direction_error_rad: float  # the largest angle between an aligned axis and its direction (rad); 0 without any
    iterations: int  # over every start tried


def solve_ik(model: RobotModel, target: IkTarget, initial: np.ndarray, *, rng: np.random.Generator | None = None,
             restarts: int = DEFAULT_RESTARTS, lower: np.ndarray | None = None, upper: np.ndarray | None = None,
             position_tolerance_m: float = POSITION_TOLERANCE_M,
             direction_tolerance_rad: float = DIRECTION_TOLERANCE_RAD) -> IkResult:
    """Joint angles (rad) that bring `target`'s point and axes where it says, within [lower, upper]
    (default the URDF's limits), starting from `initial` (rad, clipped into them) and then, given an
    rng, from up to `restarts` random starts. The best solve when none converges."""
    if target.link not in model.links:
        raise InverseKinematicsError(f"no link {target.link!r} (the robot has {', '.join(model.links)})")
    lower = model.lower if lower is None else np.asarray(lower, float)
    upper = model.upper if upper is None else np.asarray(upper, float)
    tolerances = (position_tolerance_m, direction_tolerance_rad)
    initial = np.clip(np.asarray(initial, float), lower, upper)
    movable = model.depends_on(target.link)
    starts = [initial] if rng is None else [initial, *_closest_starts(model, target, initial, movable, lower, upper,
                                                                     rng, restarts)]
    best, iterations = None, 0
    for start in starts:
        angles, used = _descend(model, target, start, movable, lower, upper)
        iterations += used
        errors = target_errors(model, target, angles)
        if best is None or _weighted(errors) < _weighted(best[1]):
            best = angles, errors
        if _within(errors, tolerances):
            break
    angles, (position, direction) = best
    return IkResult(angles, _within(best[1], tolerances), position, direction, iterations)


def target_errors(model: RobotModel, target: IkTarget, angles: np.ndarray) -> tuple[float, float]:
    """The point's distance from its target (m) and the largest axis-to-direction angle (rad) at `angles`."""
    return _errors(_linearise(model, target, np.asarray(angles, float))[0])


def _closest_starts(model, target, initial, movable, lower, upper, rng, count) -> np.ndarray:
    """`count` starts (count, n): CANDIDATE_STARTS random poses within the limits (the movable joints
    drawn, the others kept), the closest to the target first."""
    candidates = np.repeat(initial[None, :], CANDIDATE_STARTS, axis=0)
    drawn = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi), candidates.shape)
    candidates[:, movable] = drawn[:, movable]
    base_T_link = model.batch_link_poses(candidates)[target.link]
    points = base_T_link[:, :3, :3] @ target.link_p_point + base_T_link[:, :3, 3]
    cost = np.sum((points - target.base_p_target) ** 2, axis=1)
    for axis, direction in target.alignments:
        cost += np.sum((base_T_link[:, :3, :3] @ axis - direction) ** 2, axis=1) * DIRECTION_WEIGHT_M**2
    return candidates[np.argsort(cost)[:count]]


def _descend(model, target, angles, movable, lower, upper) -> tuple[np.ndarray, int]:
    """Levenberg-Marquardt from `angles` until exact or no longer improving; the angles it ends at and
    the iterations it took."""
    damping, stalls = INITIAL_DAMPING, 0
    residual, jacobian = _linearise(model, target, angles)
    for iteration in range(MAX_ITERATIONS):
        if _within(_errors(residual), (EXACT_M, EXACT_RAD)) or stalls >= STALL_STEPS:
            return angles, iteration
        gradient = jacobian.T @ residual
        # Frozen: joints that do not move the link, and joints at a limit the descent would push past.
        free = movable & ~((angles <= lower) & (gradient > 0)) & ~((angles >= upper) & (gradient < 0))
        columns = jacobian[:, free]
        normal = columns.T @ columns
        step = np.zeros_like(angles)
        step[free] = np.linalg.solve(normal + np.diag(damping * np.diag(normal) + REGULARISATION_M2), -gradient[free])
        step *= min(1.0, MAX_STEP_RAD / max(np.abs(step).max(), 1e-300))
        trial = np.clip(angles + step, lower, upper)
        trial_residual, trial_jacobian = _linearise(model, target, trial)
        cost, trial_cost = residual @ residual, trial_residual @ trial_residual
        if trial_cost < cost:
            stalls = stalls + 1 if cost - trial_cost < STALL_FRACTION * cost else 0
            angles, residual, jacobian = trial, trial_residual, trial_jacobian
            damping = max(damping / 3, MIN_DAMPING)
        else:
            damping *= 4
            if damping > MAX_DAMPING:  # no step lowers the cost: a minimum (perhaps a local one, or at a limit)
                return angles, iteration + 1
    return angles, MAX_ITERATIONS


def _linearise(model: RobotModel, target: IkTarget, angles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The stacked residual (3 + 3k,) and its Jacobian (3 + 3k, n) at `angles` (k alignments)."""
    kinematics = model.kinematics(angles)
    base_T_link = kinematics.base_T_link[target.link]
    depends = model.depends_on(target.link)
    point = transform_points(base_T_link, target.link_p_point[None, :])
    residuals = [point[0] - target.base_p_target]
    jacobians = [kinematics.point_jacobian(point, depends[None, :])[0]]
    for axis, direction in target.alignments:
        turned = base_T_link[:3, :3] @ axis
        residuals.append((turned - direction) * DIRECTION_WEIGHT_M)
        # d(R axis)/d angle_j = w_j x (R axis), w_j joint j's axis in the base frame
        jacobians.append(np.cross(kinematics.base_axes, turned).T * depends * DIRECTION_WEIGHT_M)
    return np.concatenate(residuals), np.concatenate(jacobians)


def _errors(residual: np.ndarray) -> tuple[float, float]:
    """(position error m, largest direction error rad) from a stacked residual: a direction's residual is
    the chord 2 sin(angle / 2) between the unit vectors, times DIRECTION_WEIGHT_M."""
    chords = np.linalg.norm(residual[3:].reshape(-1, 3), axis=1) / DIRECTION_WEIGHT_M
    angles = 2 * np.arcsin(np.clip(chords / 2, 0.0, 1.0))
    return float(np.linalg.norm(residual[:3])), float(angles.max(initial=0.0))


def _weighted(errors: tuple[float, float]) -> float:
    return errors[0] + DIRECTION_WEIGHT_M * errors[1]


def _within(errors: tuple[float, float], tolerances: tuple[float, float]) -> bool:
    return errors[0] <= tolerances[0] and errors[1] <= tolerances[1]


def _vector(value, name: str) -> np.ndarray:
    vector = np.asarray(value, float)
    if vector.shape != (3,) or not np.all(np.isfinite(vector)):
        raise InverseKinematicsError(f"{name} must be three finite numbers")
    return vector


def _unit(value, what: str) -> np.ndarray:
    vector = _vector(value, what)
    if abs(np.linalg.norm(vector) - 1.0) > 1e-6:
        raise InverseKinematicsError(f"{what} must be a unit vector, not {vector.tolist()}")
    return vector

"""The per-frame estimate: one GTSAM graph per image, solved by Levenberg-Marquardt.

Variables (fidex_graph.keys): the camera pose in the base frame, one angle per joint, one
encoder offset per joint when readings are given, the focal length when the intrinsics are
unknown, and the detector's inward corner shift. Factors: marker factors per board (corner
reprojection or PnP pose priors) through the kinematic chain, encoder factors
(angle - offset = reading), offset priors, soft joint limits and weak joint priors.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from fidex_graph import keys
from fidex_graph.board_observation import BoardObservation, board_pose_hypotheses, refined_pose
from fidex_graph.camera import CameraIntrinsics
from fidex_graph.config import EstimatorConfig
from fidex_graph.factors import (KinematicsCache, PosePriorSetup, huber_whitened_norm, corner_setup, make_corner_factor,
                                 make_joint_limit_factor, make_pose_prior_factor)
from fidex_graph.focal import focal_from_boards
from fidex_graph.initialisation import (MIN_PNP_MARKERS, WEAK_BOARD_MARKERS, InitialGuess, kinematic_guesses,
                                        link_hypotheses, pose_mismatch)
from fidex_graph.robot_model import RobotModel
from fidex_graph.transforms import invert

log = logging.getLogger(__name__)

OK, DEGRADED, FAILED = "ok", "degraded", "failed"
# A solve whose corner residuals exceed this RMS in sigmas tries the other starting points.
ACCEPTABLE_RMS_SIGMAS = 2.0
MAX_REJECTED_SHARE = 0.2
# A second solution whose error is within this (half a chi2 of 9) of the best makes the frame ambiguous.
AMBIGUITY_ERROR = 4.5
AMBIGUITY_SEPARATION_RAD = np.radians(1.0)


@dataclass
class FrameEstimate:
    status: str  # ok, degraded or failed
    reasons: list[str]  # why not ok, most important first
    joints: dict[str, float] = field(default_factory=dict)  # rad
    joint_sigmas: dict[str, float] = field(default_factory=dict)  # rad, 1 sigma marginals
    base_T_camera: np.ndarray | None = None  # 4x4 (m)
    camera_covariance: np.ndarray | None = None  # 6x6, base_T_camera tangent (rot rad, trans m)
    offsets: dict[str, float] | None = None  # rad, true = reading + offset
    offset_sigmas: dict[str, float] | None = None
    camera_matrix: np.ndarray | None = None  # K used; estimated when the intrinsics were unknown
    focal_sigma_px: float | None = None
    corner_shift_px: float | None = None
    boards: list[str] = field(default_factory=list)
    unobserved_joints: list[str] = field(default_factory=list)
    rejected_markers: list[int] = field(default_factory=list)
    residual_rms_px: float | None = None
    variance_factor: float | None = None  # a-posteriori chi2/dof; sigmas are inflated by it when > 1
    iterations: int = 0
    solve_ms: float = 0.0  # Levenberg-Marquardt alone, summed over every starting point tried
    estimate_ms: float = 0.0  # board observations to this estimate: PnP, initialisation, solves, covariance


@dataclass(frozen=True)
class _Problem:
    model: RobotModel
    config: EstimatorConfig
    observations: list[BoardObservation]
    camera_matrix: np.ndarray
    estimate_focal: bool
    encoders: np.ndarray | None


def estimate_frame(model: RobotModel, observations: list[BoardObservation], camera: CameraIntrinsics | None,
                   image_size: tuple[int, int], encoders: dict[str, float] | None = None,
                   config: EstimatorConfig = EstimatorConfig()) -> FrameEstimate:
    """Camera pose, joint angles and encoder offsets from one image's board observations.

    `camera` None means uncalibrated: the focal length joins the graph with the principal point
    at the image centre and no distortion. `encoders` maps joint name -> reading (rad).
    """
    start = time.perf_counter()
    width, height = image_size
    reasons: list[str] = []
    encoder_vector = _encoder_vector(model, encoders)
    if not observations:
        return FrameEstimate(FAILED, ["no boards detected"], estimate_ms=_ms(start))
    seen_links = {o.board.link for o in observations}
    if encoder_vector is None and len(seen_links) == 1 and model.root not in seen_links:
        return FrameEstimate(FAILED, [f"only one link seen ({next(iter(seen_links))}) without encoders: "
                                      "camera and joints cannot be separated"],
                             boards=[o.board.name for o in observations], estimate_ms=_ms(start))
    estimate_focal = camera is None
    if estimate_focal:
        focal = focal_from_boards(observations, width, height) or float(max(width, height))
        camera_matrix = CameraIntrinsics.pinhole(focal, width, height).camera_matrix
        reasons.append("intrinsics unknown: focal length estimated from the boards")
        if config.formulation != "corners":
            reasons.append("pose priors cannot refine the focal length: corner factors used")
            config = replace(config, formulation="corners")
    else:
        camera_matrix = camera.camera_matrix
    problem = _Problem(model, config, observations, camera_matrix, estimate_focal, encoder_vector)

    hypotheses = [(o, board_pose_hypotheses(o, camera_matrix)) for o in observations]
    guesses = _initial_guesses(problem, hypotheses)
    if not guesses:
        return FrameEstimate(FAILED, reasons + [f"no board shows {MIN_PNP_MARKERS} or more markers: nothing to place "
                                                "the camera from"], boards=[o.board.name for o in observations],
                             estimate_ms=_ms(start))
    solutions = []
    for guess in guesses:
        # Other kinematic branches are always solved: only their fits tell whether the image decides.
        if solutions and not guess.label.startswith("branch") and (
                min(s.rms_sigmas for s in solutions) < ACCEPTABLE_RMS_SIGMAS or not config.multi_start):
            continue
        solutions.append(_solve(problem, hypotheses, guess))
    best = min(solutions, key=lambda s: s.error)
    rivals = [s for s in solutions if s is not best and s.error - best.error < AMBIGUITY_ERROR
              and np.max(np.abs(s.angles() - best.angles())) > AMBIGUITY_SEPARATION_RAD]
    # Markers far off the solution are wrong detections: drop them and solve again from there.
    outliers = best.outlier_markers(config.outlier_threshold, config.huber_k) \
        if config.formulation == "corners" else set()
    rejected = []
    # Many markers off at once means a wrong solution, not wrong detections.
    if outliers and len(outliers) <= MAX_REJECTED_SHARE * sum(len(o.marker_ids) for o in observations):
        rejected = sorted(outliers)
        kept = [o2 for o in observations if (o2 := o.without(outliers)) is not None]
        problem = _Problem(model, config, kept, problem.camera_matrix, estimate_focal, encoder_vector)
        hypotheses = [(o, board_pose_hypotheses(o, camera_matrix)) for o in kept]
        solutions.append(best := _solve(problem, hypotheses, best.as_guess()))
    estimate = _report(problem, best, reasons, rejected, rivals)
    estimate.solve_ms = sum(s.lm_ms for s in solutions)
    estimate.estimate_ms = _ms(start)
    return estimate


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def _encoder_vector(model: RobotModel, encoders: dict[str, float] | None) -> np.ndarray | None:
    if encoders is None:
        return None
    unknown = set(encoders) - set(model.joint_names)
    if unknown:
        raise ValueError(f"encoder readings for unknown joints: {', '.join(sorted(unknown))}")
    missing = [name for name in model.joint_names if name not in encoders]
    if missing:
        raise ValueError(f"encoder readings missing for: {', '.join(missing)}")
    vector = np.array([float(encoders[name]) for name in model.joint_names])
    if not np.all(np.isfinite(vector)):
        raise ValueError("encoder readings must be finite numbers")
    return vector


def _neutral_angles(model: RobotModel) -> np.ndarray:
    return np.clip(np.zeros(len(model.joints)), model.lower, model.upper)


def _initial_guesses(problem: _Problem, hypotheses) -> list[InitialGuess]:
    model = problem.model
    observed = link_hypotheses(hypotheses)
    prior = problem.encoders if problem.encoders is not None else _neutral_angles(model)
    weak = [o for o, _ in hypotheses if len(o.marker_ids) < WEAK_BOARD_MARKERS]
    guesses = kinematic_guesses(model, observed, prior, weak, problem.camera_matrix)
    if problem.encoders is not None and guesses:
        # The readings themselves: from there a least-squares fit found no wrong minimum (FACTS.md).
        anchor = guesses[0]
        guesses.insert(1, InitialGuess(anchor.base_T_camera, problem.encoders.copy(), np.inf, "encoders"))
    return guesses


@dataclass
class _Solution:
    values: gtsam.Values
    graph: gtsam.NonlinearFactorGraph
    marker_factors: list[tuple[list[BoardObservation], gtsam.CustomFactor]]  # observations in residual order
    error: float  # the whole graph's at the solution
    marker_chi2: float  # sum of squared whitened marker residuals (robust cost x 2) at the solution
    marker_rows: int
    iterations: int
    converged: bool
    model: RobotModel
    lm_ms: float

    @property
    def rms_sigmas(self) -> float:
        return float(np.sqrt(self.marker_chi2 / self.marker_rows))

    def angles(self) -> np.ndarray:
        return np.array([self.values.atDouble(keys.joint_key(j)) for j in range(len(self.model.joints))])

    def as_guess(self) -> InitialGuess:
        return InitialGuess(self.values.atPose3(keys.camera_key()).matrix(), self.angles(), self.error, "previous")

    def outlier_markers(self, threshold: float, huber_k: float) -> set[int]:
        """Markers whose whitened residual norm exceeds `threshold` sigmas."""
        out = set()
        for observations, factor in self.marker_factors:
            marker_ids = np.array([i for o in observations for i in o.marker_ids])
            norms = np.linalg.norm(factor.unwhitenedError(self.values).reshape(len(marker_ids), -1), axis=1)
            out.update(marker_ids[huber_whitened_norm(norms, huber_k) > threshold].tolist())
        return out


def _solve(problem: _Problem, hypotheses, guess: InitialGuess) -> _Solution:
    model, config = problem.model, problem.config
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    cache = KinematicsCache(model)
    values.insert(keys.camera_key(), gtsam.Pose3(guess.base_T_camera))
    for j, angle in enumerate(guess.angles):
        values.insert(keys.joint_key(j), float(np.clip(angle, model.lower[j], model.upper[j])))
        graph.add(gtsam.PriorFactorDouble(keys.joint_key(j), 0.0,
                                          gtsam.noiseModel.Isotropic.Sigma(1, config.weak_joint_prior_sigma_rad)))
    graph.add(make_joint_limit_factor(model.lower, model.upper, config.joint_limit_sigma_rad))
    if problem.encoders is not None:
        _add_encoder_factors(graph, values, problem, guess)
    if problem.estimate_focal:
        values.insert(keys.focal_key(), float(problem.camera_matrix[0, 0]))
    use_shift = config.formulation == "corners" and config.model_corner_shift
    if use_shift:
        values.insert(keys.shift_key(), 0.0)
        graph.add(gtsam.PriorFactorDouble(keys.shift_key(), 0.0,
                                          gtsam.noiseModel.Isotropic.Sigma(1, config.corner_shift_prior_sigma_px)))
    marker_factors = []
    if config.formulation == "corners":
        observations = [o for o, _ in hypotheses]
        setup = corner_setup(model, observations, sigma_px=config.marker_corner_sigma_px,
                             recovered_sigma_scale=config.recovered_corner_sigma_scale,
                             huber_k=config.huber_k, camera_matrix=problem.camera_matrix,
                             estimate_focal=problem.estimate_focal, model_shift=use_shift)
        marker_factors.append((observations, make_corner_factor(model, cache, setup)))
    else:
        camera_T_base = invert(guess.base_T_camera)
        guess_poses = model.link_poses(guess.angles)
        setups = []
        for observation, board_hypotheses in hypotheses:
            board = observation.board
            predicted = camera_T_base @ guess_poses[board.link] @ board.link_T_board
            chosen = min(board_hypotheses, key=lambda h: pose_mismatch(h.camera_T_board, predicted))
            measured, covariance = refined_pose(observation, chosen.camera_T_board, problem.camera_matrix,
                                                config.marker_corner_sigma_px)
            setups.append(PosePriorSetup(board.link, board.link_T_board, measured,
                                         np.linalg.cholesky(np.linalg.inv(covariance)).T, config.huber_k))
        marker_factors.append(([o for o, _ in hypotheses], make_pose_prior_factor(model, cache, setups)))
    for _, factor in marker_factors:
        graph.add(factor)

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(1e-5)
    params.setAbsoluteErrorTol(1e-10)
    # Corner Jacobians are ~1e3 per radian in sigmas: the default lambda ceiling (1e5) stays in the
    # Gauss-Newton regime and gives up far from the solution instead of shortening the step.
    params.setlambdaUpperBound(1e12)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    start = time.perf_counter()
    result = optimizer.optimize()
    lm_ms = _ms(start)
    iterations = optimizer.iterations()
    marker_chi2 = 2 * sum(f.error(result) for _, f in marker_factors)
    rows = sum(f.dim() for _, f in marker_factors)
    return _Solution(result, graph, marker_factors, optimizer.error(), marker_chi2, rows, iterations,
                     iterations < config.max_iterations, model, lm_ms)


def _add_encoder_factors(graph, values, problem: _Problem, guess: InitialGuess) -> None:
    config = problem.config
    if len(config.offset_prior_sigma_rad) != len(problem.model.joints):
        raise ValueError("offset_prior_sigma_rad needs one sigma per joint")
    encoder_noise = gtsam.noiseModel.Isotropic.Sigma(1, config.encoder_sigma_rad)
    for j, reading in enumerate(problem.encoders):
        values.insert(keys.offset_key(j), float(guess.angles[j] - reading))
        # error = (angle - offset) - reading
        graph.add(gtsam.BetweenFactorDouble(keys.offset_key(j), keys.joint_key(j), float(reading), encoder_noise))
        graph.add(gtsam.PriorFactorDouble(keys.offset_key(j), float(config.offset_prior_mean_rad[j]),
                                          gtsam.noiseModel.Isotropic.Sigma(1, config.offset_prior_sigma_rad[j])))


def _report(problem: _Problem, solution: _Solution, reasons: list[str], rejected: list[int],
            rivals: list[_Solution]) -> FrameEstimate:
    model, config, values = problem.model, problem.config, solution.values
    names = model.joint_names
    angles = np.array([values.atDouble(keys.joint_key(j)) for j in range(len(names))])
    base_T_camera = values.atPose3(keys.camera_key()).matrix()
    if not (np.all(np.isfinite(angles)) and np.all(np.isfinite(base_T_camera))):
        return FrameEstimate(FAILED, reasons + ["solver diverged"], iterations=solution.iterations)
    free = 6 + len(names) + problem.estimate_focal + (config.formulation == "corners" and config.model_corner_shift)
    variance_factor = solution.marker_chi2 / max(solution.marker_rows - free, 1)
    inflation = max(1.0, variance_factor)
    covariance = _Covariance(solution.graph, values, inflation)
    if not covariance.ok:
        return FrameEstimate(FAILED, reasons + ["covariance not computable: information matrix singular"],
                             iterations=solution.iterations)
    sigmas = np.array([covariance.sigma(keys.joint_key(j)) for j in range(len(names))])
    if rivals:
        # Two branches fit equally: report the spread of the two-mode mixture, not one mode's sigma.
        spread = np.max([np.abs(r.angles() - angles) for r in rivals], axis=0)
        sigmas = np.sqrt(sigmas**2 + (spread / 2) ** 2)
        differing = [f"{n} {np.degrees(d):.1f} deg" for n, d in zip(names, spread) if d > AMBIGUITY_SEPARATION_RAD]
        reasons = reasons + [f"ambiguous: another kinematic branch fits as well ({', '.join(differing)} apart)"]
    estimate = FrameEstimate(
        OK, reasons,
        joints=dict(zip(names, angles.tolist())),
        joint_sigmas=dict(zip(names, sigmas.tolist())),
        base_T_camera=base_T_camera,
        camera_covariance=covariance.block(keys.camera_key()),
        camera_matrix=problem.camera_matrix.copy(),
        boards=[o.board.name for o in problem.observations],
        rejected_markers=rejected,
        variance_factor=float(variance_factor),
        iterations=solution.iterations,
    )
    if problem.estimate_focal:
        focal = values.atDouble(keys.focal_key())
        estimate.camera_matrix[0, 0] = estimate.camera_matrix[1, 1] = focal
        estimate.focal_sigma_px = covariance.sigma(keys.focal_key())
    if config.formulation == "corners" and config.model_corner_shift:
        estimate.corner_shift_px = values.atDouble(keys.shift_key())
    if config.formulation == "corners":
        estimate.residual_rms_px = solution.rms_sigmas * config.marker_corner_sigma_px
    if problem.encoders is not None:
        offsets = np.array([values.atDouble(keys.offset_key(j)) for j in range(len(names))])
        estimate.offsets = dict(zip(names, offsets.tolist()))
        estimate.offset_sigmas = {name: covariance.sigma(keys.offset_key(j)) for j, name in enumerate(names)}
    _judge(problem, solution, estimate, angles, sigmas)
    return estimate


class _Covariance:
    """Marginal covariances from the dense information matrix at the solution.

    The graph has a few dozen dimensions, so one dense inverse is cheaper than gtsam.Marginals
    and degrades gracefully on the nearly singular gauge directions of an unseen base.
    """

    def __init__(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, inflation: float):
        ordering = gtsam.Ordering()
        self._slices, offset = {}, 0
        for key in values.keys():
            ordering.push_back(key)
            dim = 6 if key == keys.camera_key() else 1
            self._slices[key] = slice(offset, offset + dim)
            offset += dim
        information, _ = graph.linearize(values).hessian(ordering)
        with np.errstate(all="ignore"):
            self._covariance = np.linalg.pinv(information, hermitian=True) * inflation
        self.ok = bool(np.all(np.isfinite(self._covariance)))

    def block(self, key: int) -> np.ndarray:
        return self._covariance[self._slices[key], self._slices[key]]

    def sigma(self, key: int) -> float:
        return float(np.sqrt(max(self.block(key)[0, 0], 0.0)))


def _judge(problem: _Problem, solution: _Solution, estimate: FrameEstimate, angles, sigmas) -> None:
    """Turn what the solve saw into a status and reasons; the numbers stay in the estimate."""
    model, config = problem.model, problem.config
    seen_links = {o.board.link for o in problem.observations}
    if model.root not in seen_links:
        if problem.encoders is None:
            estimate.reasons.append("no base board and no encoder prior: camera-shoulder_pan gauge unobservable")
        else:
            estimate.reasons.append("no base board: camera pose rests on the shoulder_pan encoder")
    unobserved = [name for name, s in zip(model.joint_names, sigmas) if s > config.unobserved_sigma_rad]
    if unobserved:
        source = "encoder + offset prior" if problem.encoders is not None else "nothing"
        estimate.reasons.append(f"unobserved joints {', '.join(unobserved)} (constrained by {source})")
    estimate.unobserved_joints = unobserved
    at_limit = [name for name, a, lo, hi in zip(model.joint_names, angles, model.lower, model.upper)
                if a < lo + config.at_limit_margin_rad or a > hi - config.at_limit_margin_rad]
    if at_limit:
        estimate.reasons.append(f"joints at a limit: {', '.join(at_limit)}")
    if not solution.converged:
        estimate.reasons.append(f"LM not converged after {solution.iterations} iterations")
    if solution.rms_sigmas > 3 * ACCEPTABLE_RMS_SIGMAS:
        estimate.reasons.append(f"corner residuals {solution.rms_sigmas:.1f} sigma RMS: model or detections off")
    if estimate.reasons:
        estimate.status = DEGRADED

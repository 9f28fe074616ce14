"""The per-frame estimate: one GTSAM graph per image, solved by Levenberg-Marquardt.

Variables (fidex_graph.graph.keys): the camera pose in the base frame, one angle per joint, one
encoder offset per joint when readings are given (and the gear play, when the caller knows the
calibration and the sides of the play: fidex_graph.graph.reading_model), the focal length when
the intrinsics are unknown, and the detector's inward corner shift. Factors: marker factors per
board (corner reprojection or PnP pose priors) through the kinematic chain, reading factors,
the calibration's prior, soft joint limits and weak joint priors.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.vision.board_observation import BoardObservation, board_pose_hypotheses
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.vision.focal import focal_from_boards
from fidex_graph.graph.frame_graph import (FORMULATIONS, FrameKeys, ImageData, MarkerFactor, add_encoder_factors,
                                           add_frame_factors, add_weak_joint_priors)
from fidex_graph.graph.initialisation import (MIN_PNP_MARKERS, WEAK_BOARD_MARKERS, InitialGuess, kinematic_guesses,
                                              link_hypotheses)
from fidex_graph.graph.reading_model import FrameReadings
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.solve.objects import (ObjectEstimate, ObjectFactor, add_object_factors, located_object,
                                       objects_without_wrong_detections)
from fidex_graph.solve.policy import (DEGRADED, FAILED, FOCAL_REASON, OK, judge, lm_params, without_markers,
                                      wrong_detections)

log = logging.getLogger(__name__)

# A solve whose corner residuals exceed this RMS in sigmas tries the other starting points.
ACCEPTABLE_RMS_SIGMAS = 2.0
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
    # Set by the trackers (fidex_graph.solve.tracker, fidex_graph.solve.batch); a lone image leaves them at their
    # defaults.
    smoothed: bool = False  # the estimate rests on other frames too
    lag_s: float | None = None  # the fixed-lag smoother's history (s); None for one image or a whole recording
    predicted: bool = False  # no board was seen: the motion model (and the encoders) carried the frame
    play: dict[str, float] | None = None  # rad, signed (reading_model): true = reading + offset - play * side
    play_sigmas: dict[str, float] | None = None
    # (2n, 2n) offsets then play, joint order: a lone solve given the calibration so far (FrameReadings)
    # sets it, for whoever fuses frames.
    calibration_covariance: np.ndarray | None = field(default=None, repr=False)
    objects: dict[str, ObjectEstimate] = field(default_factory=dict)  # by name: the objects seen (solve/objects.py)


@dataclass(frozen=True)
class _Problem:
    model: RobotModel
    config: EstimatorConfig
    image: ImageData
    encoders: np.ndarray | None
    known: FrameReadings | None = None

    @property
    def observations(self) -> list[BoardObservation]:
        return self.image.observations

    @property
    def formulation(self):
        return FORMULATIONS[self.config.formulation]

    def keys(self) -> FrameKeys:
        return FrameKeys.of_frame(len(self.model.joints), shift=self.formulation.models_shift(self.config),
                                  focal=self.image.estimate_focal)


def estimate_frame(model: RobotModel, observations: list[BoardObservation], camera: CameraIntrinsics | None,
                   image_size: tuple[int, int], encoders: dict[str, float] | None = None,
                   config: EstimatorConfig = EstimatorConfig(), known: FrameReadings | None = None,
                   objects: dict[str, tuple[ObjectSpec, list[BoardObservation]]] | None = None) -> FrameEstimate:
    """Camera pose, joint angles and encoder offsets from one image's board observations.

    `camera` None means uncalibrated: the focal length joins the graph with the principal point
    at the image centre and no distortion. `encoders` maps joint name -> reading (rad). `known`:
    the calibration so far and each joint's side of the play, from a caller that follows the
    readings (then the play is estimated too); without it every side is unknown. `objects`: name ->
    (spec, board observations) of the objects seen, located in the same graph (solve/objects.py).
    """
    start = time.perf_counter()
    width, height = image_size
    reasons: list[str] = []
    readings = encoder_vector(model, encoders)
    if not observations:
        return FrameEstimate(FAILED, ["no boards detected"], estimate_ms=_ms(start))
    seen_links = {o.board.link for o in observations}
    if readings is None and len(seen_links) == 1 and model.root not in seen_links:
        return FrameEstimate(FAILED, [f"only one link seen ({next(iter(seen_links))}) without encoders: "
                                      "camera and joints cannot be separated"],
                             boards=[o.board.name for o in observations], estimate_ms=_ms(start))
    estimate_focal = camera is None
    if estimate_focal:
        focal = focal_from_boards(observations, width, height) or float(max(width, height))
        camera_matrix = CameraIntrinsics.pinhole(focal, width, height).camera_matrix
        reasons.append(FOCAL_REASON)
        if not FORMULATIONS[config.formulation].refines_focal:
            reasons.append(f"{config.formulation} cannot refine the focal length: corner factors used")
            config = replace(config, formulation="corners")
    else:
        camera_matrix = camera.camera_matrix
    problem = _problem(model, config, observations, camera_matrix, estimate_focal, readings, known)
    guesses = _initial_guesses(problem)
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
        solutions.append(_solve(problem, guess))
    best = min(solutions, key=lambda s: s.error)
    rivals = [s for s in solutions if s is not best and s.error - best.error < AMBIGUITY_ERROR
              and np.max(np.abs(s.angles() - best.angles())) > AMBIGUITY_SEPARATION_RAD]
    # Markers far off the solution are wrong detections: drop them and solve again from there.
    outliers = wrong_detections(best.marker, best.values, config) if problem.formulation.finds_outlier_markers \
        else set()
    rejected = sorted(outliers)
    if outliers:
        problem = _problem(model, config, without_markers(observations, outliers), camera_matrix, estimate_focal,
                           readings, known)
        solutions.append(best := _solve(problem, best.as_guess()))
    if objects:
        solutions.append(best := _with_objects(problem, best, objects))
    estimate = _report(problem, best, reasons, rejected, rivals)
    estimate.solve_ms = sum(s.lm_ms for s in solutions)
    estimate.estimate_ms = _ms(start)
    return estimate


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3


def encoder_vector(model: RobotModel, encoders: dict[str, float] | None) -> np.ndarray | None:
    """Readings (rad) by joint name as a vector in model order; ValueError when they do not fit the model."""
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


def _problem(model, config, observations, camera_matrix, estimate_focal, encoders, known) -> _Problem:
    hypotheses = tuple(board_pose_hypotheses(o, camera_matrix) for o in observations)
    return _Problem(model, config, ImageData(list(observations), camera_matrix, estimate_focal, hypotheses), encoders,
                    known)


def _initial_guesses(problem: _Problem) -> list[InitialGuess]:
    model, image = problem.model, problem.image
    observed = link_hypotheses(list(zip(image.observations, image.hypotheses)))
    prior = problem.encoders if problem.encoders is not None else _neutral_angles(model)
    weak = [o for o in image.observations if len(o.marker_ids) < WEAK_BOARD_MARKERS]
    guesses = kinematic_guesses(model, observed, prior, weak, image.camera_matrix)
    if problem.encoders is not None and guesses:
        # A joint whose range reaches the +-pi seam looks the same on both sides of it: start on
        # the side the reading is on, or the offset takes up the turn.
        offsets = problem.config.offset_prior_mean_rad if problem.known is None else problem.known.calibration.offsets
        expected = problem.encoders + np.asarray(offsets)
        guesses = [replace(g, angles=nearest_turn(model, g.angles, expected)) for g in guesses]
        # The readings themselves: from there a least-squares fit found no wrong minimum (FACTS.md).
        anchor = guesses[0]
        guesses.insert(1, InitialGuess(anchor.base_T_camera, problem.encoders.copy(), np.inf, "encoders"))
    return guesses


def nearest_turn(model: RobotModel, angles: np.ndarray, expected: np.ndarray) -> np.ndarray:
    """Each angle (rad) as whichever of its turns +-2 pi, brought within the joint's limits, lies
    nearest `expected` (rad). A pose just across the seam from the limit starts at the limit."""
    out = np.array(angles, float)
    for shift in (2 * np.pi, -2 * np.pi):
        moved = np.clip(out + shift, model.lower, model.upper)
        out = np.where(np.abs(moved - expected) < np.abs(out - expected), moved, out)
    return out


@dataclass
class _Solution:
    values: gtsam.Values
    graph: gtsam.NonlinearFactorGraph
    frame_keys: FrameKeys
    marker: MarkerFactor
    error: float  # the whole graph's at the solution
    marker_chi2: float  # sum of squared whitened marker residuals (robust cost x 2) at the solution
    iterations: int
    converged: bool
    lm_ms: float
    objects: list[ObjectFactor] = field(default_factory=list)
    object_rejected: dict[str, list[int]] = field(default_factory=dict)

    @property
    def rms_sigmas(self) -> float:
        return float(np.sqrt(self.marker_chi2 / self.marker.rows))

    def angles(self) -> np.ndarray:
        return np.array([self.values.atDouble(k) for k in self.frame_keys.joints])

    def as_guess(self) -> InitialGuess:
        return InitialGuess(self.values.atPose3(self.frame_keys.camera).matrix(), self.angles(), self.error, "previous")


def _solve(problem: _Problem, guess: InitialGuess) -> _Solution:
    """Initialise, add the image's factors, solve by Levenberg-Marquardt."""
    model, config = problem.model, problem.config
    frame_keys = problem.keys()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insert(frame_keys.camera, gtsam.Pose3(guess.base_T_camera))
    if frame_keys.focal is not None:
        values.insert(frame_keys.focal, float(problem.image.camera_matrix[0, 0]))
    marker = add_frame_factors(graph, values, model, problem.image, frame_keys, config, guess.angles,
                               guess_base_T_camera=guess.base_T_camera, formulation=config.formulation)
    add_weak_joint_priors(graph, frame_keys.joints, config)
    if problem.encoders is not None:
        add_encoder_factors(graph, values, frame_keys.joints, problem.encoders, guess.angles, config, problem.known)
    return _optimised(graph, values, frame_keys, marker, config)


def _optimised(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, frame_keys: FrameKeys, marker: MarkerFactor,
               config: EstimatorConfig, **extra) -> _Solution:
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params(config))
    start = time.perf_counter()
    result = optimizer.optimize()
    lm_ms = _ms(start)
    iterations = optimizer.iterations()
    return _Solution(result, graph, frame_keys, marker, optimizer.error(), marker.chi2(result), iterations,
                     iterations < config.max_iterations, lm_ms, **extra)


def _with_objects(problem: _Problem, best: _Solution, seen: dict[str, tuple[ObjectSpec, list[BoardObservation]]]
                  ) -> _Solution:
    """The robot's solution solved again with the objects' corners; once more without their wrong
    detections, if any."""
    rejected: dict[str, list[int]] = {}
    while True:
        graph, values = gtsam.NonlinearFactorGraph(best.graph), gtsam.Values(best.values)
        added = add_object_factors(graph, values, seen, best.frame_keys, problem.image.camera_matrix, problem.config)
        solution = _optimised(graph, values, best.frame_keys, best.marker, problem.config, objects=added,
                              object_rejected=rejected)
        kept, outliers = objects_without_wrong_detections(added, solution.values, problem.config, seen)
        if not outliers or rejected:
            return solution
        seen, rejected = kept, outliers

def _report(problem: _Problem, solution: _Solution, reasons: list[str], rejected: list[int],
            rivals: list[_Solution]) -> FrameEstimate:
    model, config, values, frame_keys = problem.model, problem.config, solution.values, solution.frame_keys
    names = model.joint_names
    # Without readings nothing tells the two sides of a +-pi seam apart: report the one within the limits.
    angles = solution.angles() if problem.encoders is not None else model.within_limits(solution.angles())
    base_T_camera = values.atPose3(frame_keys.camera).matrix()
    if not (np.all(np.isfinite(angles)) and np.all(np.isfinite(base_T_camera))):
        return FrameEstimate(FAILED, reasons + ["solver diverged"], iterations=solution.iterations)
    free = 6 + len(names) + (frame_keys.focal is not None) + (frame_keys.shift is not None)
    variance_factor = solution.marker_chi2 / max(solution.marker.rows - free, 1)
    inflation = max(1.0, variance_factor)
    covariance = _Covariance(solution.graph, values, inflation)
    if not covariance.ok:
        return FrameEstimate(FAILED, reasons + ["covariance not computable: information matrix singular"],
                             iterations=solution.iterations)
    sigmas = np.array([covariance.sigma(k) for k in frame_keys.joints])
    if rivals:
        # Two branches fit equally: report the spread of the two-mode mixture, not one mode's sigma.
        spread = np.max([np.abs(r.angles() - solution.angles()) for r in rivals], axis=0)
        sigmas = np.sqrt(sigmas**2 + (spread / 2) ** 2)
        differing = [f"{n} {np.degrees(d):.1f} deg" for n, d in zip(names, spread) if d > AMBIGUITY_SEPARATION_RAD]
        reasons = reasons + [f"ambiguous: another kinematic branch fits as well ({', '.join(differing)} apart)"]
    estimate = FrameEstimate(
        OK, reasons,
        joints=dict(zip(names, angles.tolist())),
        joint_sigmas=dict(zip(names, sigmas.tolist())),
        base_T_camera=base_T_camera,
        camera_covariance=covariance.block(frame_keys.camera),
        camera_matrix=problem.image.camera_matrix.copy(),
        boards=[o.board.name for o in problem.observations],
        rejected_markers=rejected,
        variance_factor=float(variance_factor),
        iterations=solution.iterations,
    )
    if frame_keys.focal is not None:
        focal = values.atDouble(frame_keys.focal)
        estimate.camera_matrix[0, 0] = estimate.camera_matrix[1, 1] = focal
        estimate.focal_sigma_px = covariance.sigma(frame_keys.focal)
    if frame_keys.shift is not None:
        estimate.corner_shift_px = values.atDouble(frame_keys.shift)
    if solution.marker.block_rows == 8:  # corner residuals are in pixels over the corner sigma
        estimate.residual_rms_px = solution.rms_sigmas * config.marker_corner_sigma_px
    if problem.encoders is not None:
        offset_keys = [keys.offset_key(j) for j in range(len(names))]
        estimate.offsets = dict(zip(names, [values.atDouble(k) for k in offset_keys]))
        estimate.offset_sigmas = {name: covariance.sigma(k) for name, k in zip(names, offset_keys)}
        if problem.known is not None:
            play_keys = [keys.play_key(j) for j in range(len(names))]
            estimate.play = dict(zip(names, [values.atDouble(k) for k in play_keys]))
            estimate.play_sigmas = {name: covariance.sigma(k) for name, k in zip(names, play_keys)}
            estimate.calibration_covariance = covariance.joint(offset_keys + play_keys)
    estimate.objects = {entry.spec.name: located_object(values.atPose3(entry.key).matrix(), covariance.block(entry.key),
                                                        entry.marker.observations, entry.rival_base_T_object,
                                                        solution.object_rejected.get(entry.spec.name, []), entry.key)
                        for entry in solution.objects}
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
            self._slices[key] = slice(offset, offset + keys.dimension(key))
            offset += keys.dimension(key)
        information, _ = graph.linearize(values).hessian(ordering)
        with np.errstate(all="ignore"):
            self._covariance = np.linalg.pinv(information, hermitian=True) * inflation
        self.ok = bool(np.all(np.isfinite(self._covariance)))

    def block(self, key: int) -> np.ndarray:
        return self._covariance[self._slices[key], self._slices[key]]

    def joint(self, scalar_keys: list[int]) -> np.ndarray:
        rows = [self._slices[k].start for k in scalar_keys]
        return self._covariance[np.ix_(rows, rows)]

    def sigma(self, key: int) -> float:
        return float(np.sqrt(max(self.block(key)[0, 0], 0.0)))


def _judge(problem: _Problem, solution: _Solution, estimate: FrameEstimate, angles, sigmas) -> None:
    """Turn what the solve saw into a status and reasons; the numbers stay in the estimate."""
    model = problem.model
    seen_links = {o.board.link for o in problem.observations}
    if model.root not in seen_links:
        first = model.joint_names[0]  # the joint turning about the base, whose angle trades off against the camera
        if problem.encoders is None:
            estimate.reasons.append(f"no base board and no encoder prior: camera-{first} gauge unobservable")
        else:
            estimate.reasons.append(f"no base board: camera pose rests on the {first} encoder")
    then = []
    if not solution.converged:
        then.append(f"LM not converged after {solution.iterations} iterations")
    if solution.rms_sigmas > 3 * ACCEPTABLE_RMS_SIGMAS:
        then.append(f"corner residuals {solution.rms_sigmas:.1f} sigma RMS: model or detections off")
    judge(estimate, model, problem.config, angles, sigmas,
          "encoder + offset prior" if problem.encoders is not None else "nothing", then)

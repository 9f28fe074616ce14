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
from fidex_graph.solve.cameras import CameraEstimate, CameraView, best_seen_angles, candidate_poses, placed_camera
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
    # estimate_views only: each camera's pose by name (base_T_camera and its kin above are the first's);
    # empty for the one camera of estimate_frame.
    cameras: dict[str, CameraEstimate] = field(default_factory=dict)


@dataclass(frozen=True)
class _View:
    """One camera's image in a problem: its place in the list is its index in the keys."""

    image: ImageData
    name: str | None = None  # None: the one camera of estimate_frame, reported as base_T_camera alone


@dataclass(frozen=True)
class _Problem:
    model: RobotModel
    config: EstimatorConfig
    views: tuple[_View, ...]
    encoders: np.ndarray | None
    known: FrameReadings | None = None

    @property
    def image(self) -> ImageData:
        """The first camera's image: the one of a one-camera problem."""
        return self.views[0].image

    @property
    def observations(self) -> list[BoardObservation]:
        """Every camera's board observations, camera by camera."""
        return [o for view in self.views for o in view.image.observations]

    @property
    def formulation(self):
        return FORMULATIONS[self.config.formulation]

    def keys(self, camera: int = 0) -> FrameKeys:
        return FrameKeys.of_frame(len(self.model.joints), shift=self.formulation.models_shift(self.config),
                                  focal=self.views[camera].image.estimate_focal, camera=camera)


@dataclass(frozen=True)
class _Start:
    """Where a solve starts: the joints, and every camera's pose by its index."""

    base_T_cameras: tuple[np.ndarray, ...]  # 4x4 (m), one per view
    angles: np.ndarray  # (n,) rad
    label: str

    @classmethod
    def of(cls, guess: InitialGuess) -> "_Start":
        return cls((guess.base_T_camera,), guess.angles, guess.label)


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
    camera_matrix = _starting_camera_matrix(observations, camera, image_size)
    if estimate_focal:
        reasons.append(FOCAL_REASON)
        if not FORMULATIONS[config.formulation].refines_focal:
            reasons.append(f"{config.formulation} cannot refine the focal length: corner factors used")
            config = replace(config, formulation="corners")
    problem = _problem(model, config, [(observations, camera_matrix, estimate_focal, None)], readings, known)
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
        solutions.append(_solve(problem, _Start.of(guess)))
    best, rivals = _best_and_rivals(solutions)
    problem, best, rejected = _without_wrong_detections(problem, best, solutions)
    if objects:
        solutions.append(best := _with_objects(problem, best, objects))
    estimate = _report(problem, best, reasons, rejected, rivals)
    estimate.solve_ms = sum(s.lm_ms for s in solutions)
    estimate.estimate_ms = _ms(start)
    return estimate


def estimate_views(model: RobotModel, views: list[CameraView], encoders: dict[str, float] | None = None,
                   config: EstimatorConfig = EstimatorConfig(), known: FrameReadings | None = None) -> FrameEstimate:
    """Joint angles, encoder offsets and every camera's pose from several cameras' images of one instant.

    Each view brings its own intrinsics (None: its focal length estimated), image size, pose and
    corner shift; the joints, offsets and play are shared. Every camera's corners enter one graph
    through the one frame builder. The start: each camera solved alone (estimate_frame), each
    joint from the camera that sees it best, every camera placed against those angles; each lone
    solution is a start of its own when the mixed one fits poorly. The estimate's `cameras` hold
    each camera's pose by name; its `base_T_camera` is the first's that saw a board. A camera that
    saw nothing, or nothing it can be placed from, is left out and said so; when no camera can be
    solved alone, nothing gives the joints a start and the estimate fails with each camera's reasons.
    """
    start = time.perf_counter()
    names = [view.name for view in views]
    if not views or len(set(names)) != len(names):
        raise ValueError(f"estimate_views needs one or more cameras with distinct names, got {names}")
    readings = encoder_vector(model, encoders)
    lone = {view.name: estimate_frame(model, view.observations, view.camera, view.image_size, encoders, config, known)
            for view in views}
    solved = {view.name: lone[view.name] for view in views if lone[view.name].status != FAILED}
    seeing = [view for view in views if view.observations]
    reasons = [f"camera {view.name}: no boards detected" for view in views if not view.observations]
    if not solved:
        return FrameEstimate(FAILED, [f"camera {view.name}: {'; '.join(lone[view.name].reasons)}" for view in views],
                             estimate_ms=_ms(start))
    if any(view.camera is None for view in seeing):
        reasons.append(FOCAL_REASON)
        if not FORMULATIONS[config.formulation].refines_focal:
            config = replace(config, formulation="corners")
    # A camera its lone solve could not place (one link seen, say) is placed against the others'
    # joints; an uncalibrated one starts at the focal length its lone solve found.
    problem = _problem(model, config, [(view.observations, lone[view.name].camera_matrix
                                        if lone[view.name].camera_matrix is not None
                                        else _starting_camera_matrix(view.observations, view.camera, view.image_size),
                                        view.camera is None, view.name) for view in seeing], readings, known)
    starts = _view_starts(model, solved)
    first_poses = _placements(problem, starts[0][0], lone)  # the first start's, kept for its solve below
    reasons += [f"camera {view.name}: no pose puts its boards in front of it"
                for view, pose in zip(problem.views, first_poses) if pose is None]
    problem = replace(problem, views=tuple(view for view, pose in zip(problem.views, first_poses) if pose is not None))
    if not problem.views:
        return FrameEstimate(FAILED, reasons, estimate_ms=_ms(start))
    first_poses = [pose for pose in first_poses if pose is not None]
    solutions = []
    for index, (angles, label) in enumerate(starts):
        if solutions and (min(s.rms_sigmas for s in solutions) < ACCEPTABLE_RMS_SIGMAS or not config.multi_start):
            break
        poses = first_poses if index == 0 else _placements(problem, angles, lone)
        if all(pose is not None for pose in poses):
            solutions.append(_solve(problem, _Start(tuple(poses), angles, label)))
    best, rivals = _best_and_rivals(solutions)
    problem, best, rejected = _without_wrong_detections(problem, best, solutions)
    estimate = _report(problem, best, reasons, rejected, rivals)
    estimate.solve_ms = sum(s.lm_ms for s in solutions) + sum(e.solve_ms for e in lone.values())
    estimate.estimate_ms = _ms(start)
    return estimate


def _placements(problem: _Problem, angles: np.ndarray, lone: dict[str, FrameEstimate]) -> list[np.ndarray | None]:
    """Each camera placed against the chain at `angles` (rad), from its lone pose or its boards' IPPE
    poses; None for a camera no candidate puts in front of its boards."""
    return [placed_camera(problem.model, angles, view.image.observations, view.image.camera_matrix,
                          [p for p in [lone[view.name].base_T_camera] if p is not None]
                          + candidate_poses(problem.model, angles, view.image.observations, view.image.hypotheses))[0]
            for view in problem.views]


def _view_starts(model: RobotModel, solved: dict[str, FrameEstimate]) -> list[tuple[np.ndarray, str]]:
    """Starting angles for the cameras' joint solve (from the lone solves that answered, by camera
    name): each joint from the camera seeing it best, then each camera's own solution, the one that
    observes most joints first."""
    angles = {name: np.array([e.joints[n] for n in model.joint_names]) for name, e in solved.items()}
    sigmas = [np.array([e.joint_sigmas[n] for n in model.joint_names]) for e in solved.values()]
    order = sorted(solved, key=lambda name: len(solved[name].unobserved_joints))
    return [(best_seen_angles(list(angles.values()), sigmas), "best seen")] + [(angles[name], f"camera {name}")
                                                                               for name in order]


def _best_and_rivals(solutions: list["_Solution"]) -> tuple["_Solution", list["_Solution"]]:
    """The lowest-error solution, and the others that fit about as well on another kinematic branch."""
    best = min(solutions, key=lambda s: s.error)
    rivals = [s for s in solutions if s is not best and s.error - best.error < AMBIGUITY_ERROR
              and np.max(np.abs(s.angles() - best.angles())) > AMBIGUITY_SEPARATION_RAD]
    return best, rivals


def _without_wrong_detections(problem: "_Problem", best: "_Solution", solutions: list["_Solution"]
                              ) -> tuple["_Problem", "_Solution", list[list[int]]]:
    """Markers far off the solution are wrong detections: each camera's go, and the problem is
    solved again from there (the new solution appended to `solutions`). Returns the problem, its
    best solution and each camera's rejected marker ids."""
    if not problem.formulation.finds_outlier_markers:
        return problem, best, [[] for _ in problem.views]
    outliers = [wrong_detections(marker, best.values, problem.config) for marker in best.markers]
    if not any(outliers):
        return problem, best, [[] for _ in problem.views]
    views = [(without_markers(view.image.observations, wrong), view.image.camera_matrix, view.image.estimate_focal,
              view.name) for view, wrong in zip(problem.views, outliers)]
    problem = _problem(problem.model, problem.config, views, problem.encoders, problem.known)
    solutions.append(best := _solve(problem, best.as_start()))
    return problem, best, [sorted(wrong) for wrong in outliers]


def _starting_camera_matrix(observations: list[BoardObservation], camera: CameraIntrinsics | None,
                            image_size: tuple[int, int]) -> np.ndarray:
    """The calibration's K, or (uncalibrated) a first focal length from the boards with the principal
    point at the image centre."""
    if camera is not None:
        return camera.camera_matrix
    width, height = image_size
    focal = focal_from_boards(observations, width, height) or float(max(width, height))
    return CameraIntrinsics.pinhole(focal, width, height).camera_matrix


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


def _problem(model, config, views, encoders, known) -> _Problem:
    """`views`: (observations, camera_matrix, estimate_focal, name) per camera."""
    return _Problem(model, config, tuple(
        _View(ImageData(list(observations), camera_matrix, estimate_focal,
                        tuple(board_pose_hypotheses(o, camera_matrix) for o in observations)), name)
        for observations, camera_matrix, estimate_focal, name in views), encoders, known)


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
    camera_keys: tuple[FrameKeys, ...]  # one per view, sharing the joints
    markers: tuple[MarkerFactor, ...]  # one per view
    error: float  # the whole graph's at the solution
    marker_chi2: float  # sum of squared whitened marker residuals (robust cost x 2) at the solution
    iterations: int
    converged: bool
    lm_ms: float
    objects: list[ObjectFactor] = field(default_factory=list)
    object_rejected: dict[str, list[int]] = field(default_factory=dict)

    @property
    def frame_keys(self) -> FrameKeys:
        """The first camera's keys (the joints are every camera's)."""
        return self.camera_keys[0]

    @property
    def marker(self) -> MarkerFactor:
        return self.markers[0]

    @property
    def marker_rows(self) -> int:
        return sum(m.rows for m in self.markers)

    @property
    def rms_sigmas(self) -> float:
        return float(np.sqrt(self.marker_chi2 / self.marker_rows))

    def angles(self) -> np.ndarray:
        return np.array([self.values.atDouble(k) for k in self.frame_keys.joints])

    def base_T_camera(self, camera: int = 0) -> np.ndarray:
        return self.values.atPose3(self.camera_keys[camera].camera).matrix()

    def as_start(self) -> _Start:
        return _Start(tuple(self.base_T_camera(i) for i in range(len(self.camera_keys))), self.angles(), "previous")


def _solve(problem: _Problem, start: _Start) -> _Solution:
    """Initialise, add every camera's image through the one frame builder, solve by Levenberg-Marquardt."""
    model, config = problem.model, problem.config
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    camera_keys, markers = [], []
    for index, (view, base_T_camera) in enumerate(zip(problem.views, start.base_T_cameras)):
        frame_keys = problem.keys(index)
        values.insert(frame_keys.camera, gtsam.Pose3(base_T_camera))
        if frame_keys.focal is not None:
            values.insert(frame_keys.focal, float(view.image.camera_matrix[0, 0]))
        markers.append(add_frame_factors(graph, values, model, view.image, frame_keys, config, start.angles,
                                         guess_base_T_camera=base_T_camera, formulation=config.formulation,
                                         joints_added=index > 0))
        camera_keys.append(frame_keys)
    joints = camera_keys[0].joints
    add_weak_joint_priors(graph, joints, config)
    if problem.encoders is not None:
        add_encoder_factors(graph, values, joints, problem.encoders, start.angles, config, problem.known)
    return _optimised(graph, values, tuple(camera_keys), tuple(markers), config)


def _optimised(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, camera_keys: tuple[FrameKeys, ...],
               markers: tuple[MarkerFactor, ...], config: EstimatorConfig, **extra) -> _Solution:
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params(config))
    start = time.perf_counter()
    result = optimizer.optimize()
    lm_ms = _ms(start)
    iterations = optimizer.iterations()
    return _Solution(result, graph, camera_keys, markers, optimizer.error(), sum(m.chi2(result) for m in markers),
                     iterations, iterations < config.max_iterations, lm_ms, **extra)


def _with_objects(problem: _Problem, best: _Solution, seen: dict[str, tuple[ObjectSpec, list[BoardObservation]]]
                  ) -> _Solution:
    """The robot's solution solved again with the objects' corners; once more without their wrong
    detections, if any."""
    rejected: dict[str, list[int]] = {}
    while True:
        graph, values = gtsam.NonlinearFactorGraph(best.graph), gtsam.Values(best.values)
        added = add_object_factors(graph, values, seen, best.frame_keys, problem.image.camera_matrix, problem.config)
        solution = _optimised(graph, values, best.camera_keys, best.markers, problem.config, objects=added,
                              object_rejected=rejected)
        kept, outliers = objects_without_wrong_detections(added, solution.values, problem.config, seen)
        if not outliers or rejected:
            return solution
        seen, rejected = kept, outliers

def _report(problem: _Problem, solution: _Solution, reasons: list[str], rejected: list[list[int]],
            rivals: list[_Solution]) -> FrameEstimate:
    """The estimate at `solution`; `rejected`: each camera's markers dropped as wrong detections."""
    model, config, values, frame_keys = problem.model, problem.config, solution.values, solution.frame_keys
    names = model.joint_names
    # Without readings nothing tells the two sides of a +-pi seam apart: report the one within the limits.
    angles = solution.angles() if problem.encoders is not None else model.within_limits(solution.angles())
    poses = [solution.base_T_camera(i) for i in range(len(problem.views))]
    if not (np.all(np.isfinite(angles)) and np.all(np.isfinite(poses))):
        return FrameEstimate(FAILED, reasons + ["solver diverged"], iterations=solution.iterations)
    free = len(names) + sum(6 + (k.focal is not None) + (k.shift is not None) for k in solution.camera_keys)
    variance_factor = solution.marker_chi2 / max(solution.marker_rows - free, 1)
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
    cameras = [_camera_estimate(view, keys_, values, covariance, wrong)
               for view, keys_, wrong in zip(problem.views, solution.camera_keys, rejected)]
    first = cameras[0]
    estimate = FrameEstimate(
        OK, reasons,
        joints=dict(zip(names, angles.tolist())),
        joint_sigmas=dict(zip(names, sigmas.tolist())),
        base_T_camera=first.base_T_camera,
        camera_covariance=first.covariance,
        camera_matrix=first.camera_matrix,
        focal_sigma_px=first.focal_sigma_px,
        corner_shift_px=first.corner_shift_px,
        # Several cameras may see one board: each board once, in the order the cameras saw them.
        boards=list(dict.fromkeys(o.board.name for o in problem.observations)),
        rejected_markers=sorted({i for wrong in rejected for i in wrong}),
        variance_factor=float(variance_factor),
        iterations=solution.iterations,
        cameras={view.name: camera for view, camera in zip(problem.views, cameras) if view.name is not None},
    )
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


def _camera_estimate(view: _View, frame_keys: FrameKeys, values: gtsam.Values, covariance: "_Covariance",
                     rejected: list[int]) -> CameraEstimate:
    """One camera's pose, intrinsics and corner shift at the solution."""
    camera = CameraEstimate(values.atPose3(frame_keys.camera).matrix(), covariance.block(frame_keys.camera),
                            view.image.camera_matrix.copy(), boards=[o.board.name for o in view.image.observations],
                            rejected_markers=list(rejected))
    if frame_keys.focal is not None:
        camera.camera_matrix[0, 0] = camera.camera_matrix[1, 1] = values.atDouble(frame_keys.focal)
        camera.focal_sigma_px = covariance.sigma(frame_keys.focal)
    if frame_keys.shift is not None:
        camera.corner_shift_px = values.atDouble(frame_keys.shift)
    return camera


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

"""The solve policy: what the per-frame, fixed-lag and batch solves decide the same way.

Every decision a solve makes about its measurements rather than its structure lives here once:
which markers are wrong detections, the Levenberg-Marquardt settings, how wide a prior taken from
another solve is, and how an estimate's numbers become its status and reasons. The settings
themselves (sigmas, thresholds, the robot's offset priors from robot.toml) are EstimatorConfig's
(fidex_graph.graph.config); this module says how they are applied.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.frame_graph import MarkerFactor, MarkerFit
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.vision.board_observation import BoardObservation

OK, DEGRADED, FAILED = "ok", "degraded", "failed"

# Many markers off at once means a wrong solution, not wrong detections.
MAX_REJECTED_SHARE = 0.2
# Levenberg-Marquardt stops when an iteration lowers the error by less than this share of it: on a
# 300-frame recording (error ~3e4) that is 0.03, far under one sigma of any variable.
LM_RELATIVE_ERROR_TOL = 1e-6
# A pose taken from another solve as a prior (the lone solve at a tracker's start, the causal pass in
# the batch) is widened by this: the image's own corners enter the graph again and must decide...
BORROWED_CAMERA_VARIANCE_SCALE = 100.0
# ...and kept within 1 rad and 1 m (1-sigma): wider says nothing more and leaves the system ill-conditioned
# (a frame without the base board or readings places the camera only up to a turn about the pan axis).
BORROWED_CAMERA_MAX_VARIANCE = 1.0
# A focal length taken from another solve as a prior: its sigma widened by this, for the same reason.
BORROWED_FOCAL_SIGMA_SCALE = 10.0
# A camera pose less certain than this (1-sigma translation, m) is said to be settling.
CAMERA_SETTLED_M = 2e-3
PREDICTED_REASON = "no boards seen: predicted from the motion model"
FOCAL_REASON = "intrinsics unknown: focal length estimated from the boards"


def wrong_detections(marker: MarkerFactor, values: gtsam.Values, config: EstimatorConfig) -> set[int]:
    """The markers of `marker` that the solution at `values` says were detected wrongly."""
    return wrong_detections_in(marker.fit(values), marker.observations, config)


def wrong_detections_in(fit: MarkerFit, observations: list[BoardObservation], config: EstimatorConfig) -> set[int]:
    """The markers that a marker factor's `fit` says were detected wrongly (`observations`: the factor's).

    A marker whose whitened residual exceeds config.outlier_threshold is off the fit; but not when
    many are off at once, nor when most of one board's are: a board off as a whole means its link's
    angle is wrong (the fit shows it), not its detections.
    """
    outliers = fit.outlier_markers(config.outlier_threshold, config.huber_k)
    if not outliers or len(outliers) > MAX_REJECTED_SHARE * sum(len(o.marker_ids) for o in observations):
        return set()
    if any(sum(i in outliers for i in o.marker_ids) > len(o.marker_ids) / 2 for o in observations):
        return set()
    return outliers


def without_markers(observations: list[BoardObservation], markers: set[int]) -> list[BoardObservation]:
    """The observations without `markers`; a board left with too few corners goes."""
    return [kept for o in observations if (kept := o.without(markers)) is not None]


def lm_params(config: EstimatorConfig) -> gtsam.LevenbergMarquardtParams:
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(LM_RELATIVE_ERROR_TOL)
    params.setAbsoluteErrorTol(1e-10)
    # Corner Jacobians are ~1e3 per radian in sigmas: the default lambda ceiling (1e5) stays in the
    # Gauss-Newton regime and gives up far from the solution instead of shortening the step.
    params.setlambdaUpperBound(1e12)
    return params


def borrowed_camera_covariance(covariance: np.ndarray) -> np.ndarray:
    """Another solve's camera covariance as this one's prior: widened, bounded, safe for a noise model."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T) * BORROWED_CAMERA_VARIANCE_SCALE)
    return regularised((vectors * np.minimum(values, BORROWED_CAMERA_MAX_VARIANCE)) @ vectors.T)


def borrowed_focal_sigma(focal_px: float, sigma_px: float | None) -> float:
    """The prior sigma (px) of a focal length another solve found with `sigma_px` (None: a guess)."""
    return BORROWED_FOCAL_SIGMA_SCALE * sigma_px if sigma_px else focal_px


def regularised(covariance: np.ndarray) -> np.ndarray:
    """A covariance made safely positive definite for a noise model (symmetrised, tiny ridge)."""
    covariance = 0.5 * (covariance + covariance.T)
    return covariance + 1e-12 * np.eye(len(covariance))


def unseen_joints(model: RobotModel, observations: list[BoardObservation]) -> np.ndarray:
    """(n,) bool: the joints that move none of the observed boards."""
    seen = np.zeros(len(model.joints), bool)
    for observation in observations:
        seen |= model.depends_on(observation.board.link)
    return ~seen


def judge(estimate, model: RobotModel, config: EstimatorConfig, angles: np.ndarray, sigmas: np.ndarray,
          constrained_by: str, then: list[str] = ()) -> None:
    """An estimate's status from its reasons. `estimate` (a FrameEstimate) holds the reasons of its
    situation already; the reasons every solve gives alike follow (joints nothing observes,
    `constrained_by` saying what holds them; joints at a limit), then the solve's own `then`."""
    unobserved = [n for n, s in zip(model.joint_names, sigmas) if s > config.unobserved_sigma_rad]
    if unobserved:
        estimate.reasons.append(f"unobserved joints {', '.join(unobserved)} (constrained by {constrained_by})")
    estimate.unobserved_joints = unobserved
    at_limit = [n for n, a, lo, hi in zip(model.joint_names, angles, model.lower, model.upper)
                if a < lo + config.at_limit_margin_rad or a > hi - config.at_limit_margin_rad]
    if at_limit:
        estimate.reasons.append(f"joints at a limit: {', '.join(at_limit)}")
    estimate.reasons.extend(then)
    if estimate.reasons:
        estimate.status = DEGRADED


def judge_smoothed(estimate, model: RobotModel, config: EstimatorConfig, angles: np.ndarray, sigmas: np.ndarray,
                   has_readings: bool, estimate_focal: bool) -> None:
    """`judge` for a frame of the tracker or the batch, whose state rests on other frames too."""
    if estimate.predicted:
        estimate.reasons.insert(0, PREDICTED_REASON)
    if estimate_focal:
        estimate.reasons.append(FOCAL_REASON)
    camera_sigma_m = float(np.sqrt(np.trace(estimate.camera_covariance[3:, 3:])))
    unsettled = [f"camera pose uncertain ({camera_sigma_m * 1e3:.1f} mm): not settled since it moved, "
                 "or no board fixes it"] if camera_sigma_m > CAMERA_SETTLED_M else []
    judge(estimate, model, config, angles, sigmas, "encoder + offset prior" if has_readings else "the motion model",
          unsettled)

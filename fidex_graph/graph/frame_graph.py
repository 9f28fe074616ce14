"""What one image contributes to a graph: the seam the per-frame, fixed-lag and batch solves share.

A caller decides which variables an image's factors act on (`FrameKeys`: the camera pose may be
the session's one pose or this frame's own; the corner shift this frame's own) and adds everything
the image contributes with `add_frame_factors`: its joint angles with their soft limits, its corner
shift and its prior, its marker factor. The per-frame estimator (fidex_graph.solve.estimator) adds
weak joint priors and, with readings, `add_encoder_factors` (the reading model of
fidex_graph.graph.reading_model), and solves one image; the tracker and
the batch smoother tie many images together with their own motion and calibration factors
(fidex_graph.graph.temporal_factors).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.vision.board_observation import BoardObservation, PoseHypothesis, refined_pose
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.factors import (KinematicsCache, PosePriorSetup, corner_setup, huber_whitened_norm,
                                       insert_double, make_corner_factor, make_joint_limit_factor,
                                       make_pose_prior_factor)
from fidex_graph.graph.initialisation import pose_mismatch
from fidex_graph.graph.reading_model import FrameReadings, add_calibration, lone_reading_factor, make_reading_factor
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.model.transforms import invert

@dataclass(frozen=True)
class FrameKeys:
    """The variables one image's factors act on."""

    camera: int  # base_T_camera
    joints: tuple[int, ...]  # one angle per joint, model order
    shift: int | None = None  # the detector's inward corner shift, when modelled
    focal: int | None = None  # the focal length, when the intrinsics are unknown

    @classmethod
    def of_frame(cls, joint_count: int, frame: int = 0, camera_segment: int = 0, *, shift: bool = True,
                 focal: bool = False, camera: int = 0) -> "FrameKeys":
        """Frame `frame`'s keys as seen by camera `camera` (its index among the cameras seeing the
        frame): the joints are the frame's, whichever camera; the pose, shift and focal length the camera's."""
        return cls(keys.camera_key(camera_segment, camera), tuple(keys.joint_key(j, frame) for j in range(joint_count)),
                   keys.shift_key(frame, camera) if shift else None, keys.focal_key(camera) if focal else None)


@dataclass(frozen=True)
class ImageData:
    """One image's measurements, as every formulation needs them."""

    observations: list[BoardObservation]
    camera_matrix: np.ndarray  # K used for the undistorted corners; its focal length is the initial one if estimated
    estimate_focal: bool = False
    hypotheses: tuple[list[PoseHypothesis], ...] = ()  # per observation, IPPE poses (pose-prior formulation)


@dataclass(frozen=True)
class MarkerFit:
    """A marker factor evaluated once at some values: what the solves judge its fit by."""

    residual: np.ndarray  # whitened blocks under the robust loss, stacked: squared norm = 2 x the error
    marker_ids: np.ndarray  # the observations' markers in order: a corner factor has one block per marker

    @property
    def chi2(self) -> float:
        """Sum of squared whitened residuals under the robust loss."""
        return float(self.residual @ self.residual)

    def outlier_markers(self, threshold: float, huber_k: float) -> set[int]:
        """Markers whose whitened residual norm exceeds `threshold` sigmas (corner factors only)."""
        norms = np.linalg.norm(self.residual.reshape(len(self.marker_ids), -1), axis=1)
        return set(self.marker_ids[huber_whitened_norm(norms, huber_k) > threshold].tolist())


@dataclass
class MarkerFactor:
    """An image's marker factor and the observations its residual blocks come from, in order."""

    factor: gtsam.CustomFactor
    observations: list[BoardObservation]
    block_rows: int  # residual rows per block: 8 per marker (corners) or 6 per board (pose priors)

    def fit(self, values: gtsam.Values) -> MarkerFit:
        """The factor evaluated at `values` (which may hold more variables than its own)."""
        return MarkerFit(np.asarray(self.factor.unwhitenedError(values), float),
                         np.array([i for o in self.observations for i in o.marker_ids]))

    def chi2(self, values: gtsam.Values) -> float:
        """Sum of squared whitened residuals under the robust loss (2 x the factor's error)."""
        return self.fit(values).chi2

    @property
    def rows(self) -> int:
        return self.factor.dim()


class CornerFormulation:
    """Every detected corner reprojected through the chain: the per-marker robust factor."""

    name = "corners"
    refines_focal = True
    finds_outlier_markers = True

    def models_shift(self, config: EstimatorConfig) -> bool:
        return config.model_corner_shift

    def factor(self, model: RobotModel, cache: KinematicsCache, image: ImageData, frame_keys: FrameKeys,
               config: EstimatorConfig, guess_base_T_camera: np.ndarray, guess_angles: np.ndarray) -> MarkerFactor:
        setup = corner_setup(model, image.observations, sigma_px=config.marker_corner_sigma_px,
                             recovered_sigma_scale=config.recovered_corner_sigma_scale, huber_k=config.huber_k,
                             camera_matrix=image.camera_matrix, estimate_focal=image.estimate_focal,
                             model_shift=frame_keys.shift is not None)
        factor = make_corner_factor(cache, setup, frame_keys.camera, frame_keys.joints, frame_keys.focal,
                                    frame_keys.shift)
        return MarkerFactor(factor, list(image.observations), 8)


class PosePriorFormulation:
    """One PnP pose per board as a measurement of the chain, the released reference code's way of
    seeing the boards; the IPPE solution is chosen against the starting point's prediction."""

    name = "pose_priors"
    refines_focal = False
    finds_outlier_markers = False

    def models_shift(self, config: EstimatorConfig) -> bool:
        return False

    def factor(self, model: RobotModel, cache: KinematicsCache, image: ImageData, frame_keys: FrameKeys,
               config: EstimatorConfig, guess_base_T_camera: np.ndarray, guess_angles: np.ndarray) -> MarkerFactor:
        camera_T_base = invert(guess_base_T_camera)
        guess_poses = model.link_poses(guess_angles)
        setups = []
        for observation, board_hypotheses in zip(image.observations, image.hypotheses):
            board = observation.board
            predicted = camera_T_base @ guess_poses[board.link] @ board.link_T_board
            chosen = min(board_hypotheses, key=lambda h: pose_mismatch(h.camera_T_board, predicted))
            measured, covariance = refined_pose(observation, chosen.camera_T_board, image.camera_matrix,
                                                config.marker_corner_sigma_px)
            setups.append(PosePriorSetup(board.link, board.link_T_board, measured,
                                         np.linalg.cholesky(np.linalg.inv(covariance)).T, config.huber_k))
        factor = make_pose_prior_factor(cache, setups, frame_keys.camera, frame_keys.joints)
        return MarkerFactor(factor, list(image.observations), 6)


FORMULATIONS = {f.name: f for f in (CornerFormulation(), PosePriorFormulation())}


def add_frame_factors(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, model: RobotModel,
                      image: ImageData, frame_keys: FrameKeys, config: EstimatorConfig, angles: np.ndarray,
                      shift_px: float = 0.0, guess_base_T_camera: np.ndarray | None = None,
                      formulation: str = "corners", joints_added: bool = False) -> MarkerFactor | None:
    """Everything one image contributes, added to `graph`, its new variables to `values`: the joint
    angles (started at `angles`, brought within the limits) with their soft limits and, when boards
    were seen, the corner shift (started at `shift_px`) with its prior and the marker factor, the
    last factor added and returned (None when no board was seen). The camera's, the focal length's
    and the calibration's variables are the caller's: frames share them.

    Several cameras seeing the same instant add one image each on the same joint keys:
    `joints_added` says another camera's image added the joints (and their limits) already, so
    this one adds only its own shift and marker factor (`angles` then only guides the pose priors).

    The guess matters only to the pose-prior formulation, which picks each board's IPPE pose by it;
    the tracker and the batch use corners only (they reject wrong detections marker by marker).
    """
    if not joints_added:
        for key, angle, lower, upper in zip(frame_keys.joints, angles, model.lower, model.upper):
            insert_double(values, key, np.clip(angle, lower, upper))
        graph.add(make_joint_limit_factor(model.lower, model.upper, config.joint_limit_sigma_rad, frame_keys.joints))
    if not image.observations:
        return None
    if frame_keys.shift is not None:
        insert_double(values, frame_keys.shift, shift_px)
        graph.add(gtsam.PriorFactorDouble(frame_keys.shift, 0.0,
                                          gtsam.noiseModel.Isotropic.Sigma(1, config.corner_shift_prior_sigma_px)))
    return add_marker_factor(graph, model, image, frame_keys, config, guess_base_T_camera, angles, formulation)


def add_marker_factor(graph: gtsam.NonlinearFactorGraph, model: RobotModel, image: ImageData,
                      frame_keys: FrameKeys, config: EstimatorConfig, guess_base_T_camera: np.ndarray | None = None,
                      guess_angles: np.ndarray | None = None, formulation: str = "corners") -> MarkerFactor:
    """The image's marker factor, added to `graph` (also to replace a frame's marker factor once its
    wrong detections are out)."""
    cache = KinematicsCache(model)
    marker = FORMULATIONS[formulation].factor(model, cache, image, frame_keys, config, guess_base_T_camera,
                                              guess_angles)
    graph.add(marker.factor)
    return marker


def add_weak_joint_priors(graph: gtsam.NonlinearFactorGraph, joint_keys: tuple[int, ...],
                          config: EstimatorConfig) -> None:
    """Priors that keep joints nothing observes defined without biasing observed ones (a lone image,
    or the first frame of a track)."""
    weak = gtsam.noiseModel.Isotropic.Sigma(1, config.weak_joint_prior_sigma_rad)
    for key in joint_keys:
        graph.add(gtsam.PriorFactorDouble(key, 0.0, weak))


def add_encoder_factors(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, joint_keys: tuple[int, ...],
                        readings: np.ndarray, angles: np.ndarray, config: EstimatorConfig,
                        known: FrameReadings | None = None) -> None:
    """One image's readings (fidex_graph.graph.reading_model). Alone: its own offsets (started at
    `angles` - readings) within the configured prior, every side unknown, the reading's sigma
    covering the play. With what a caller knows (`known`): its calibration's offsets and play as
    the prior, and each joint's side."""
    n = len(joint_keys)
    if len(config.offset_prior_sigma_rad) != n:
        raise ValueError("offset_prior_sigma_rad needs one sigma per joint")
    offset_keys = tuple(keys.offset_key(j) for j in range(n))
    if known is None:
        for joint, offset, mean, sigma, angle, reading in zip(joint_keys, offset_keys, config.offset_prior_mean_rad,
                                                              config.offset_prior_sigma_rad, angles, readings):
            values.insert(offset, float(angle - reading))
            graph.add(lone_reading_factor(joint, offset, reading, config.reading_with_play_sigma_rad))
            graph.add(gtsam.PriorFactorDouble(offset, float(mean), gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
        return
    play_keys = tuple(keys.play_key(j) for j in range(n))
    mean, covariance = known.calibration.mean_and_covariance()
    add_calibration(graph, values, offset_keys + play_keys, mean[:2 * n], covariance[:2 * n, :2 * n])
    graph.add(make_reading_factor(joint_keys, offset_keys, play_keys, readings, known.sides, known.sigmas()))

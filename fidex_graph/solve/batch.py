"""The batch smoother: one graph over a recording, each frame solved with every other.

The same per-image factors (fidex_graph.graph.frame_graph), motion factors
(fidex_graph.graph.temporal_factors) and reading model (fidex_graph.graph.reading_model) as the
fixed-lag tracker, over all frames at once and solved by
Levenberg-Marquardt, so each frame's state rests on the frames after it as well as before.
Shared by the frames: the camera, one pose per static segment (the causal pass starts a new
segment where it found a bump) or one per frame (moving); one set of encoder offsets and gear
play (re-homing does not happen within a recording); and, for readings in a recording's own
units, one scale per joint (the motor map: angle = scale * reading + offset - play * side).
The causal tracker's pass over the recording gives every variable its starting point.

A recording longer than SmoothingOptions.window_frames (fidex_graph.solve.smoothing) is solved in
windows that add up to this one solve (fidex_graph.solve.batch_windows), so memory stays flat.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import gtsam
import numpy as np

from fidex_graph.graph import keys, levenberg_marquardt
from fidex_graph.graph.block_marginals import Layout, Marginals, marginals as block_marginals
from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.solve.estimator import FrameEstimate
from fidex_graph.graph.frame_graph import (FrameKeys, ImageData, MarkerFactor, add_frame_factors, add_marker_factor,
                                           add_weak_joint_priors)
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.solve.objects import located_object, object_marker_factor
from fidex_graph.graph.reading_model import (ReadingModel, add_calibration, gravity_sides, make_reading_factor,
                                             play_sides, unknown_runs, unknown_side_sigmas)
from fidex_graph.graph.temporal_factors import frame_interval, make_constant_velocity_factor
from fidex_graph.solve.policy import (OK, borrowed_camera_covariance, borrowed_focal_sigma, judge_smoothed, lm_params,
                                      regularised, without_markers, wrong_detections)

# A scale's prior (a share of its starting value): wide, so the recording decides.
SCALE_PRIOR_SHARE = 0.2
CAMERA_SEGMENT_REASON = "camera moved: a new camera pose from this frame"


@dataclass(frozen=True)
class BatchFrame:
    stamp: float  # s
    observations: list[BoardObservation]
    readings: np.ndarray | None  # (n,) rad, or the recording's own units when the batch has scales
    start_angles: np.ndarray  # (n,) rad: the causal pass's estimate, the starting point
    start_base_T_camera: np.ndarray  # 4x4, m
    start_camera_covariance: np.ndarray  # 6x6
    camera_segment: int = 0  # which static camera pose this frame sees from
    # name -> (board observations, pose key, start base_T_object): the objects the causal pass located
    # here, each on its static stretch's pose variable
    objects: dict[str, tuple[list[BoardObservation], int, np.ndarray]] = field(default_factory=dict)


@dataclass(frozen=True)
class Outside:
    """What the rest of a recording says of a window of it (fidex_graph.solve.batch_windows), in place
    of the priors a whole recording's solve takes from the causal pass."""

    cameras: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # segment -> (pose, 6x6 cov.)
    entry: tuple[np.ndarray, np.ndarray] | None = None  # the first frame's joints: (angles, sigmas) (n,) rad
    focal: tuple[float, float] | None = None  # (focal length, sigma) px, when it is estimated


@dataclass
class BatchResult:
    estimates: list[FrameEstimate]
    calibration: ReadingModel | None
    cameras: dict[int, tuple[np.ndarray, np.ndarray]]  # segment -> (base_T_camera, 6x6 covariance)
    iterations: int
    solve_ms: float
    phases_ms: dict[str, float] = field(default_factory=dict)  # CPU ms: build, optimise, reject, marginals, report


def solve(model: RobotModel, frames: list[BatchFrame], camera: CameraIntrinsics | None, image_size: tuple[int, int],
          calibration: ReadingModel, config: EstimatorConfig = EstimatorConfig(),
          tracking: TrackerConfig = TrackerConfig(),
          held_by_gravity: np.ndarray | None = None, outside: Outside = Outside()) -> BatchResult:
    """Every frame's state, the calibration and the cameras from one graph over `frames`.

    `calibration` is the prior of the shared reading model (its covariance, or its sigmas), its mean
    the starting point; `held_by_gravity` (n,) bool: the joints whose sides come from gravity
    (reading_model.held_by_gravity), not the motion; `outside`: for a window of a long recording,
    what the rest of it says (fidex_graph.solve.batch_windows) — its cameras and focal length
    replace the causal pass's widened priors and are started from, its entry replaces the weak
    priors a recording's first frame gets.

    The cost of the result is never above the starting point's: Levenberg-Marquardt only descends,
    and once wrong detections are out the second solve starts from whichever of the first solution
    and the causal pass fits the cleaned graph better.
    """
    clock = _Clock()
    problem = _Graph(model, frames, camera, image_size, calibration, config, tracking,
                     np.zeros(len(model.joints), bool) if held_by_gravity is None else held_by_gravity, outside)
    clock.lap("build")
    result, iterations = problem.optimise(problem.values)
    clock.lap("optimise")
    rejected = problem.reject_outliers(result)
    clock.lap("reject")
    if rejected:
        start = min((result, problem.values), key=problem.graph.error)
        result, more = problem.optimise(start)
        iterations += more
        clock.lap("optimise")
    return problem.report(result, rejected, iterations, clock)


class _Clock:
    """The CPU time (ms, a shared machine's fairer measure) of a solve's phases, summed by name, and its wall time."""

    def __init__(self):
        self.begun, self.last = time.perf_counter(), time.process_time()
        self.phases_ms: dict[str, float] = {}

    def lap(self, phase: str) -> None:
        now = time.process_time()
        self.phases_ms[phase] = self.phases_ms.get(phase, 0.0) + (now - self.last) * 1e3
        self.last = now

    @property
    def wall_ms(self) -> float:
        return (time.perf_counter() - self.begun) * 1e3


def surest_camera(frames: list[BatchFrame], segment: int) -> BatchFrame:
    """The frame of a static camera segment whose starting camera the causal pass was surest of."""
    return min((f for f in frames if f.camera_segment == segment), key=lambda f: np.trace(f.start_camera_covariance[3:, 3:]))


class _Graph:
    """The batch graph of one window and what reporting needs of it."""

    def __init__(self, model, frames, camera, image_size, calibration, config, tracking, held_by_gravity,
                 outside: Outside):
        self.model, self.frames, self.camera, self.image_size = model, frames, camera, image_size
        self.config, self.tracking, self.calibration = config, tracking, calibration
        self.n = len(model.joints)
        self.graph, self.values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.markers: dict[int, tuple[int, MarkerFactor]] = {}  # frame -> (graph index, its marker factor)
        self.has_readings = any(f.readings is not None for f in frames)
        self.held_by_gravity, self.outside = held_by_gravity, outside
        self.sides, self.unknown_frames = self._sides() if self.has_readings else (None, None)
        self._add_cameras(outside.cameras)
        if self.has_readings:
            self._add_calibration()
        if self.estimate_focal:
            self._add_focal()
        for t, frame in enumerate(frames):
            self._add_frame(t, frame)

    @property
    def estimate_focal(self) -> bool:
        return self.camera is None

    # -------------------------------------------------------------- building

    def _camera_key(self, t: int) -> int:
        moving = self.tracking.camera_motion == "moving"
        return keys.camera_key(t if moving else self.frames[t].camera_segment)

    def _add_cameras(self, priors: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
        tracking = self.tracking
        for t, frame in enumerate(self.frames):
            key = self._camera_key(t)
            if self.values.exists(key):
                continue
            # The keyframe solve's camera (a window inside a long recording), else the causal pass's, widened.
            pose, covariance = priors[frame.camera_segment] if frame.camera_segment in priors else \
                self.camera_prior(t)
            self.values.insert(key, gtsam.Pose3(pose))
            if tracking.camera_motion == "static" or t == 0:
                self.graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(pose), gtsam.noiseModel.Gaussian.Covariance(
                    regularised(covariance))))
            if tracking.camera_motion == "moving" and t > 0:
                dt = frame_interval(frame.stamp, self.frames[t - 1].stamp)
                sigmas = np.concatenate([np.full(3, tracking.camera_speed_rad_s * dt),
                                         np.full(3, tracking.camera_speed_m_s * dt)])
                self.graph.add(gtsam.BetweenFactorPose3(self._camera_key(t - 1), key, gtsam.Pose3(),
                                                        gtsam.noiseModel.Diagonal.Sigmas(sigmas)))

    def camera_prior(self, t: int) -> tuple[np.ndarray, np.ndarray]:
        """The causal pass's camera as frame t's camera prior (pose, covariance), widened: a static
        segment's from the frame of it whose camera the causal pass was surest of."""
        start = self.frames[t] if self.tracking.camera_motion == "moving" else \
            surest_camera(self.frames, self.frames[t].camera_segment)
        return start.start_base_T_camera, borrowed_camera_covariance(start.start_camera_covariance)

    def calibration_keys(self) -> list[int]:
        out = [keys.offset_key(j) for j in range(self.n)] + [keys.play_key(j) for j in range(self.n)]
        return out + ([keys.scale_key(j) for j in range(self.n)] if self.calibration.scales is not None else [])

    def _add_calibration(self) -> None:
        mean, covariance = self.calibration.mean_and_covariance()
        add_calibration(self.graph, self.values, self.calibration_keys(), mean, regularised(covariance))

    def _sides(self) -> tuple[np.ndarray, np.ndarray]:
        """(T, n) each frame's side of each joint's play, from the readings' history (in their units; a
        negative scale counts against the joint's axis) or, for the joints held by gravity, from gravity at
        the causal pass's angles; and (T, n) the frames in a row it was unknown."""
        n, tracking = self.n, self.tracking
        scales = np.ones(n) if self.calibration.scales is None else self.calibration.scales
        readings = np.array([np.full(n, np.nan) if f.readings is None else f.readings for f in self.frames])
        unit = np.abs(scales)
        sides, unknown_frames = play_sides(readings, tracking.moving_reading_rad / unit, tracking.play_crossed_rad / unit)
        sides = np.sign(scales) * sides
        held = self.held_by_gravity
        if not held.any():
            return sides, unknown_frames
        gravity = gravity_sides(self.model, np.array([f.start_angles for f in self.frames]))
        sides[:, held] = gravity[:, held]
        unknown_frames[:, held] = unknown_runs(gravity)[:, held]
        return sides, unknown_frames

    def _add_focal(self) -> None:
        guess = float(max(self.image_size))
        focal, sigma = self.outside.focal or (guess, borrowed_focal_sigma(guess, None))
        self.values.insert(keys.focal_key(), focal)
        self.graph.add(gtsam.PriorFactorDouble(keys.focal_key(), focal, gtsam.noiseModel.Isotropic.Sigma(1, sigma)))

    def _image(self, observations: list[BoardObservation]) -> ImageData:
        if self.camera is not None:
            return ImageData(observations, self.camera.camera_matrix)
        return ImageData(observations, CameraIntrinsics.pinhole(float(max(self.image_size)),
                                                                *self.image_size).camera_matrix, True)

    def frame_keys(self, t: int) -> FrameKeys:
        return FrameKeys(self._camera_key(t), tuple(keys.joint_key(j, t) for j in range(self.n)),
                         keys.shift_key(t) if self.config.model_corner_shift else None,
                         keys.focal_key() if self.estimate_focal else None)

    def _add_frame(self, t: int, frame: BatchFrame) -> None:
        model, config, tracking = self.model, self.config, self.tracking
        frame_keys = self.frame_keys(t)
        marker = add_frame_factors(self.graph, self.values, model, self._image(frame.observations), frame_keys, config,
                                   frame.start_angles)
        if marker is not None:
            self.markers[t] = (self.graph.size() - 1, marker)
        camera_matrix = self._image([]).camera_matrix
        for observations, key, start in frame.objects.values():
            if not self.values.exists(key):
                self.values.insert(key, gtsam.Pose3(start))
            self.graph.add(object_marker_factor(observations, key, frame_keys, camera_matrix, config).factor)
        constant_velocity = tracking.motion_model == "constant_velocity"
        if constant_velocity:
            self._add_velocity(t, frame)
        if t == 0 and self.outside.entry is not None:
            for key, angle, sigma in zip(frame_keys.joints, *self.outside.entry):
                self.graph.add(gtsam.PriorFactorDouble(key, float(angle), gtsam.noiseModel.Isotropic.Sigma(1, sigma)))
        elif t == 0:
            add_weak_joint_priors(self.graph, frame_keys.joints, config)
        elif not constant_velocity:
            noise = gtsam.noiseModel.Isotropic.Sigma(1, tracking.joint_speed_rad_s *
                                                     frame_interval(frame.stamp, self.frames[t - 1].stamp))
            for j in range(self.n):
                self.graph.add(gtsam.BetweenFactorDouble(keys.joint_key(j, t - 1), keys.joint_key(j, t), 0.0, noise))
        if frame.readings is not None:
            scales = tuple(keys.scale_key(j) for j in range(self.n)) if self.calibration.scales is not None else None
            self.graph.add(make_reading_factor(frame_keys.joints, tuple(keys.offset_key(j) for j in range(self.n)),
                                               tuple(keys.play_key(j) for j in range(self.n)), frame.readings,
                                               self.sides[t], unknown_side_sigmas(
                                                   self.sides[t], self.unknown_frames[t],
                                                   tracking.reading_at_stop_sigma_rad, tracking.play_spread_rad),
                                               tracking.encoder_huber_k, scales))

    def _add_velocity(self, t: int, frame: BatchFrame) -> None:
        velocity_keys = [keys.velocity_key(j, t) for j in range(self.n)]
        if t + 1 < len(self.frames):
            dt = frame_interval(self.frames[t + 1].stamp, frame.stamp)
            velocities = (self.frames[t + 1].start_angles - frame.start_angles) / dt
        else:
            velocities = np.zeros(self.n)
        for key, velocity in zip(velocity_keys, velocities):
            self.values.insert(key, float(velocity))
        if t == 0:
            still = gtsam.noiseModel.Isotropic.Sigma(1, self.tracking.joint_speed_rad_s)
            for key in velocity_keys:
                self.graph.add(gtsam.PriorFactorDouble(key, 0.0, still))
            return
        dt = frame_interval(frame.stamp, self.frames[t - 1].stamp)
        joints = range(self.n)
        previous = (tuple(keys.joint_key(j, t - 1) for j in joints), tuple(keys.velocity_key(j, t - 1) for j in joints))
        current = (tuple(keys.joint_key(j, t) for j in joints), tuple(velocity_keys))
        self.graph.add(make_constant_velocity_factor(previous, current, dt, self.tracking.acceleration_psd))

    # -------------------------------------------------------------- solving

    def optimise(self, values: gtsam.Values) -> tuple[gtsam.Values, int]:
        # gtsam's optimiser would copy the whole Values into every Python factor (levenberg_marquardt)
        return levenberg_marquardt.optimise(self.graph, values, lm_params(self.config), self.ordering())

    def ordering(self) -> gtsam.Ordering:
        """COLAMD with the shared variables eliminated last: the frames then eliminate along the chain, each
        clique a frame, its neighbour and the shared block, so fill and memory grow with the frames, not their
        square (unconstrained, COLAMD eliminates a shared variable early and couples every frame it touches)."""
        return gtsam.Ordering.ColamdConstrainedLastNonlinearFactorGraph(self.graph, self.layout().shared)

    def reject_outliers(self, values: gtsam.Values) -> dict[int, list[int]]:
        """Drop the wrong detections (fidex_graph.solve.policy) from their frames' marker factors; frame -> ids."""
        rejected = {}
        for t, (index, marker) in list(self.markers.items()):
            outliers = wrong_detections(marker, values, self.config)
            if not outliers:
                continue
            replacement = gtsam.NonlinearFactorGraph()
            new = add_marker_factor(replacement, self.model, self._image(without_markers(marker.observations, outliers)),
                                    self.frame_keys(t), self.config)
            self.graph.replace(index, new.factor)
            self.markers[t] = (index, new)
            rejected[t] = sorted(outliers)
        return rejected

    # -------------------------------------------------------------- reporting

    def layout(self) -> Layout:
        """Each frame's own variables, and those the frames share (for block_marginals)."""
        frames = []
        for t, frame in enumerate(self.frames):
            frame_keys = self.frame_keys(t)
            block = list(frame_keys.joints)
            if frame.observations and frame_keys.shift is not None:
                block.append(frame_keys.shift)
            if self.tracking.motion_model == "constant_velocity":
                block += [keys.velocity_key(j, t) for j in range(self.n)]
            if self.tracking.camera_motion == "moving":
                block.append(frame_keys.camera)
            frames.append(block)
        shared = [] if self.tracking.camera_motion == "moving" else \
            sorted({self._camera_key(t) for t in range(len(self.frames))})
        shared += self.calibration_keys() if self.has_readings else []
        shared += sorted({key for frame in self.frames for _, key, _ in frame.objects.values()})
        return Layout(frames, shared + ([keys.focal_key()] if self.estimate_focal else []))

    def report(self, values: gtsam.Values, rejected: dict[int, list[int]], iterations: int,
               clock: _Clock) -> BatchResult:
        marginals = block_marginals(self.graph, values, self.layout())
        clock.lap("marginals")
        names = self.model.joint_names
        calibration = self._calibration(values, marginals) if self.has_readings else None
        cameras = {}
        for t, frame in enumerate(self.frames):
            key = self._camera_key(t)
            if frame.camera_segment not in cameras or self.tracking.camera_motion == "moving":
                cameras[frame.camera_segment] = (values.atPose3(key).matrix(), marginals.of(key))
        estimates = []
        for t, frame in enumerate(self.frames):
            frame_keys = self.frame_keys(t)
            angles = np.array([values.atDouble(k) for k in frame_keys.joints])
            sigmas = np.sqrt(np.maximum(np.diag(marginals.of(*frame_keys.joints)), 0.0))
            base_T_camera = values.atPose3(frame_keys.camera).matrix()
            camera_matrix = self._image([]).camera_matrix.copy()
            reasons = [CAMERA_SEGMENT_REASON] if t > 0 and frame.camera_segment != self.frames[t - 1].camera_segment \
                else []
            estimate = FrameEstimate(OK, reasons, joints=dict(zip(names, angles.tolist())),
                                     joint_sigmas=dict(zip(names, sigmas.tolist())), base_T_camera=base_T_camera,
                                     camera_covariance=marginals.of(frame_keys.camera),
                                     camera_matrix=camera_matrix, boards=[o.board.name for o in frame.observations],
                                     rejected_markers=rejected.get(t, []), smoothed=True,
                                     predicted=not frame.observations)
            if self.estimate_focal:
                camera_matrix[0, 0] = camera_matrix[1, 1] = values.atDouble(keys.focal_key())
                estimate.focal_sigma_px = float(np.sqrt(marginals.of(keys.focal_key())[0, 0]))
            if frame_keys.shift is not None and frame.observations:
                estimate.corner_shift_px = values.atDouble(frame_keys.shift)
            if t in self.markers:
                marker = self.markers[t][1]
                estimate.residual_rms_px = float(np.sqrt(marker.chi2(values) / marker.rows)) * \
                    self.config.marker_corner_sigma_px
            estimate.objects = {name: located_object(values.atPose3(key).matrix(), marginals.of(key), observations,
                                                     key=key)
                                for name, (observations, key, _) in frame.objects.items()}
            if calibration is not None:
                estimate.offsets = dict(zip(names, calibration.offsets.tolist()))
                estimate.offset_sigmas = dict(zip(names, calibration.offset_sigmas.tolist()))
                estimate.play = dict(zip(names, calibration.play.tolist()))
                estimate.play_sigmas = dict(zip(names, calibration.play_sigmas.tolist()))
            judge_smoothed(estimate, self.model, self.config, angles, sigmas, calibration is not None,
                           self.estimate_focal)
            estimates.append(estimate)
        clock.lap("report")
        return BatchResult(estimates, calibration, cameras, iterations, clock.wall_ms, dict(clock.phases_ms))

    def _calibration(self, values: gtsam.Values, marginals: Marginals) -> ReadingModel:
        calibration_keys = self.calibration_keys()
        mean = np.array([values.atDouble(k) for k in calibration_keys])
        covariance = marginals.of(*calibration_keys)
        sigmas = np.sqrt(np.maximum(np.diag(covariance), 0.0))
        n = self.n
        scaled = self.calibration.scales is not None
        return ReadingModel(mean[:n], sigmas[:n], mean[n:2 * n], sigmas[n:2 * n], mean[2 * n:] if scaled else None,
                            sigmas[2 * n:] if scaled else None, covariance, self.held_by_gravity.copy())

"""The fixed-lag tracker: every frame's state from the frames up to it, one iSAM2 update a frame.

Per frame t the graph gains the frame's joint angles (and velocities with the constant-velocity
model), its corner shift, its marker factor (fidex_graph.graph.frame_graph: the same factors as one
image's), soft joint limits, a motion factor from frame t-1 and, with readings, a reading factor
with the gear play (fidex_graph.graph.reading_model: the side of the play from the readings'
history). Shared by the frames: the camera pose
(`static`: one pose per segment of TrackerConfig.segment_s tied by a slow random walk; `moving`:
one per frame), the encoder offsets and the play (one value per segment, random walk), and the
focal length when the intrinsics are unknown. A WindowSmoother (iSAM2 eliminating in time
order) holds the frames of the last TrackerConfig.lag_s at most: then the window is condensed
into a prior on what the frames to come depend on (the newest frame and the shared variables),
which keeps the cost of an update flat (plain iSAM2 grows without bound because the shared
variables tie every frame together).

A new frame starts from the prediction. Markers far off the updated fit are wrong detections
and leave the graph. A frame whose corners still fit badly is solved alone
(fidex_graph.solve.estimator): if the lone solution fits and puts the camera elsewhere, the camera
was bumped; if it fits otherwise, the track was lost; either way the smoother restarts from
the lone solution, keeping what it knew of everything else (the camera too, unless bumped). The
first frame, and the first after a gap longer than TrackerConfig.max_gap_s, start the same way.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.solve.estimator import FrameEstimate, encoder_vector, estimate_frame
from fidex_graph.graph.factors import insert_double
from fidex_graph.graph.frame_graph import (FrameKeys, ImageData, MarkerFactor, add_frame_factors,
                                           add_marker_factor, add_weak_joint_priors)
from fidex_graph.solve.policy import (CAMERA_SETTLED_M, FAILED, OK, borrowed_camera_covariance, borrowed_focal_sigma,
                                      judge_smoothed, regularised, without_markers, wrong_detections_in)
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.solve.objects import ObjectFactor, located_object, object_marker_factor, started_object
from fidex_graph.graph.reading_model import (FrameReadings, PlaySide, ReadingModel, add_calibration,
                                             make_reading_factor, unknown_side_sigmas)
from fidex_graph.graph.temporal_factors import frame_interval, make_constant_velocity_factor
from fidex_graph.model.transforms import rotation_angle
from fidex_graph.graph.window_smoother import WindowSmoother

# A variable is relinearised when its estimate moves this far from where its factors were linearised,
# per kind (keys' letters, fidex_graph.graph.keys; rad, m, px or rad/s), and a frame's second update
# runs only when its first moved some variable that far. A joint's second-order error is about
# f / z * lever * delta^2 / 2: at 1e-2 rad, a 0.4 m lever 0.5 m from a 900 px camera, 0.04 px, a
# sixth of the corner noise. The camera, the objects, offsets and play are tighter: every frame of
# the window has a factor on them, and at 3e-3 their second-order error is still ~0.01 px. The velocities and
# the corner shift enter only linear terms (the motion factor; the shift along fixed directions):
# relinearising them changes nothing. Measured: docs/tracking.md, "The second update".
RELINEARIZE_THRESHOLDS = {"c": (3e-3,) * 6, "b": (3e-3,) * 6, "o": 3e-3, "p": 3e-3, "q": 1e-2, "v": np.inf,
                          "k": 1e-3, "f": 1e-3, "s": np.inf}

# The lone solve is trusted over the track when its corners fit within this (RMS, sigmas).
LONE_FIT_RMS_SIGMAS = 2.0
# A lone solve places the camera well enough to tell a bump when its 1-sigma is within these (rad, m).
BUMP_CAMERA_SIGMA = (0.02, 0.02)
# So many frames after a (re)start the track is settled enough to tell wrong detections by their misfit.
SETTLING_FRAMES = 5
BUMP_REASON = "camera moved: its pose re-estimated from this frame"
LOST_REASON = "track lost: re-initialised from this frame"
NUMERIC_RESTART_REASON = "the window's linear system was indeterminate: re-initialised from this frame"
MISFIT_REASON = "corner residuals"


@dataclass(frozen=True)
class TrackedFrame:
    """What the tracker is given for one frame."""

    stamp: float  # s, the image's capture time
    observations: list[BoardObservation]
    readings: dict[str, float] | None = None  # rad, true = reading + offset - play * side
    # The objects seen: name -> (spec, board observations) (fidex_graph.vision.board_observation.group_by_object)
    objects: dict[str, tuple[ObjectSpec, list[BoardObservation]]] = field(default_factory=dict)


@dataclass
class _Carried:
    """What a restart keeps of the track before it."""

    base_T_camera: np.ndarray | None = None
    camera_covariance: np.ndarray | None = None  # 6x6, Pose3 tangent
    calibration_mean: np.ndarray | None = None  # offsets then plays (2n,), rad
    calibration_covariance: np.ndarray | None = None  # (2n, 2n)
    focal: float | None = None  # px


@dataclass
class _Track:
    """The joints since the track's (re)start: the last reported frame's, which predict the next."""

    angles: np.ndarray  # (n,) rad
    stamp: float  # s, of those angles
    velocity: np.ndarray  # (n,) rad/s
    shift_px: float  # the last seen frame's corner shift
    updated: float  # s, the stamp of the window's last update
    length: int = 0  # frames reported since the start

    def predicted(self, stamp: float, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
        return np.clip(self.angles + self.velocity * (stamp - self.stamp), lower, upper)


@dataclass
class _Segments:
    """The segments of the slowly walking shared variables that the frames now see (key indices)."""

    camera: int
    calibration: int | None  # None until a reading brings the offsets and play in
    started: float  # s, when the current segments began


@dataclass
class _ObjectTrack:
    """An object's pose variable in its current static stretch (a shared variable of the window)."""

    key: int
    rival_base_T_object: np.ndarray | None  # its other start, when the two fit about as well


@dataclass
class _Reporting:
    """What the reports so far have seen, kept across restarts."""

    settled_camera: np.ndarray | None = None  # 4x4: the static camera's last reported pose, once it settled


class FixedLagTracker:
    """Feed it frames in time order with `update`; each returns that frame's causal estimate.

    `camera` None means uncalibrated: the focal length is one more shared variable (principal
    point at the image centre, no distortion).
    """

    def __init__(self, model: RobotModel, camera: CameraIntrinsics | None, image_size: tuple[int, int],
                 config: EstimatorConfig = EstimatorConfig(), tracking: TrackerConfig = TrackerConfig()):
        self.model = model
        self.camera = camera
        self.image_size = image_size
        self.config = config
        self.tracking = tracking
        self._n = len(model.joints)
        self._frame = -1  # key index of the last frame added; never reused, so restarts need no cleanup
        self._carried = _Carried()
        self._reporting = _Reporting()
        self._play_side = PlaySide(tracking.moving_reading_rad, tracking.play_crossed_rad)
        self._sides: np.ndarray | None = None  # the current frame's side of each joint's play
        # The track's state, set by each (re)start; the window None when not tracking.
        self._window: WindowSmoother | None = None
        self._track: _Track | None = None
        self._segments: _Segments | None = None
        self._objects: dict[str, _ObjectTrack] = {}  # the objects of this track, by name
        self._object_stretches: dict[str, int] = {}  # by name: static stretches started, over every track
        self._object_names: list[str] = []  # every object ever seen, in order: its key index

    # -------------------------------------------------------------- public

    @property
    def tracking_now(self) -> bool:
        return self._window is not None

    def predict(self, stamp: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(base_T_camera, angles) the track expects at `stamp` (s), or None when not tracking."""
        if self._window is None:
            return None
        return self._camera_estimate(), self._track.predicted(stamp, self.model.lower, self.model.upper)

    def focal_px(self) -> float:
        """The focal length in use (px): the calibration's, else the track's estimate or a first guess."""
        if self.camera is not None:
            return float(self.camera.camera_matrix[0, 0])
        if self._window is not None:
            return float(self._window.estimate(keys.focal_key()))
        return self._image([]).camera_matrix[0, 0]

    def update(self, frame: TrackedFrame) -> FrameEstimate:
        start = time.perf_counter()
        readings = encoder_vector(self.model, frame.readings)
        self._sides = None if readings is None else self._play_side.update(readings)
        if self._window is not None and frame.stamp - self._track.updated > self.tracking.max_gap_s:
            self._stop(keep_camera=True)
        try:
            estimate = self._start(frame, readings, []) if self._window is None else self._track_frame(frame, readings)
        except RuntimeError as err:  # gtsam's IndeterminateSystemException: start again, never stop serving
            if "Indeterminate" not in str(err):
                raise
            estimate = self._restart_numerically(frame, readings)
        estimate.estimate_ms = (time.perf_counter() - start) * 1e3
        return estimate

    def _restart_numerically(self, frame: TrackedFrame, readings: np.ndarray | None) -> FrameEstimate:
        """Start again after gtsam found the system indeterminate (a failed update leaves iSAM2
        unreadable): from the frame and what was carried, and if that is indeterminate too (a
        carried camera this frame's boards cannot pin), from the frame alone."""
        for carried in (self._carried, replace(self._carried, base_T_camera=None, camera_covariance=None)):
            self._window, self._carried = None, carried
            try:
                return self._start(frame, readings, [NUMERIC_RESTART_REASON])
            except RuntimeError as err:
                if "Indeterminate" not in str(err):
                    raise
        self._window = None
        return self._lone_estimate(frame, readings)

    # -------------------------------------------------------------- starting

    def _start(self, frame: TrackedFrame, readings: np.ndarray | None, reasons: list[str]) -> FrameEstimate:
        """Start the smoother at this frame from its lone solution, with priors on what was carried over."""
        lone = self._lone_estimate(frame, readings)
        if lone.status == FAILED:
            return lone
        carried = self._carried
        if self.tracking.camera_motion == "static" and carried.base_T_camera is not None:
            base_T_camera, camera_covariance = carried.base_T_camera, carried.camera_covariance
        else:
            base_T_camera = lone.base_T_camera
            camera_covariance = borrowed_camera_covariance(lone.camera_covariance)
        self._frame += 1
        t = self._frame
        angles = np.array([lone.joints[n] for n in self.model.joint_names])
        shift = lone.corner_shift_px or 0.0
        self._window = WindowSmoother(RELINEARIZE_THRESHOLDS)
        self._track = _Track(angles, frame.stamp, np.zeros(self._n), shift, frame.stamp)
        self._segments = _Segments(t, None, frame.stamp)
        self._objects = {}
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        values.insert(keys.camera_key(t), gtsam.Pose3(base_T_camera))
        factors.add(gtsam.PriorFactorPose3(keys.camera_key(t), gtsam.Pose3(base_T_camera),
                                           gtsam.noiseModel.Gaussian.Covariance(regularised(camera_covariance))))
        add_weak_joint_priors(factors, self._joint_keys(t), self.config)
        if self.tracking.motion_model == "constant_velocity":
            still = gtsam.noiseModel.Isotropic.Sigma(1, self.tracking.joint_speed_rad_s)
            for j in range(self._n):
                insert_double(values, keys.velocity_key(j, t), 0.0)
                factors.add(gtsam.PriorFactorDouble(keys.velocity_key(j, t), 0.0, still))
        if self._estimate_focal:
            focal = carried.focal or float(lone.camera_matrix[0, 0])
            values.insert(keys.focal_key(), focal)
            factors.add(gtsam.PriorFactorDouble(keys.focal_key(), focal, gtsam.noiseModel.Isotropic.Sigma(
                1, borrowed_focal_sigma(focal, lone.focal_sigma_px))))
        if readings is not None or carried.calibration_mean is not None:
            self._add_calibration(factors, values, t)
        marker = self._add_frame(factors, values, t, frame, readings, angles, shift)
        self._add_objects(factors, values, t, frame)
        self._update(factors, values, frame.stamp)
        kept = [r for r in lone.reasons if r.startswith("ambiguous")]
        return self._report(frame, t, reasons + kept, marker is not None, [])

    def _add_calibration(self, factors, values, t: int) -> None:
        """Offsets and play of segment t with their prior: what was carried over, else the configured one."""
        offset_keys, play_keys = self._offset_keys(t), self._play_keys(t)
        carried = self._carried
        if carried.calibration_mean is not None:
            mean, covariance = carried.calibration_mean, carried.calibration_covariance
        else:
            mean = np.concatenate([self.config.offset_prior_mean_rad, np.full(self._n, self.tracking.play_prior_rad)])
            covariance = np.diag(np.concatenate([self.config.offset_prior_sigma_rad,
                                                 np.full(self._n, self.tracking.play_prior_sigma_rad)]) ** 2)
        add_calibration(factors, values, (*offset_keys, *play_keys), mean, regularised(covariance))
        self._segments.calibration = t

    def _lone_estimate(self, frame: TrackedFrame, readings: np.ndarray | None) -> FrameEstimate:
        """The frame solved on its own, with the calibration carried over and the sides, if any."""
        carried, known, n = self._carried, None, self._n
        if readings is not None and carried.calibration_mean is not None:
            mean, sigmas = carried.calibration_mean, np.sqrt(np.diag(carried.calibration_covariance))
            known = FrameReadings(ReadingModel(mean[:n], sigmas[:n], mean[n:], sigmas[n:],
                                               covariance=regularised(carried.calibration_covariance)),
                                  self._sides, self.tracking.reading_at_stop_sigma_rad)
        return estimate_frame(self.model, frame.observations, self.camera, self.image_size, frame.readings,
                              self.config, known)

    def _stop(self, keep_camera: bool) -> None:
        """Stop the smoother, carrying over the calibration (and the camera when `keep_camera`)."""
        window, carried = self._window, self._carried
        if keep_camera:
            carried.base_T_camera = self._camera_estimate()
            carried.camera_covariance = window.isam.marginalCovariance(keys.camera_key(self._segments.camera))
        else:
            carried.base_T_camera = carried.camera_covariance = None
        if self._estimate_focal:
            carried.focal = window.estimate(keys.focal_key())
        if self._segments.calibration is not None:
            calibration = list(self._calibration_keys(self._segments.calibration))
            carried.calibration_mean = np.array([window.estimate(k) for k in calibration])
            carried.calibration_covariance = window.joint_covariance(calibration)
        self._window = None

    # -------------------------------------------------------------- tracking

    def _track_frame(self, frame: TrackedFrame, readings: np.ndarray | None) -> FrameEstimate:
        self._frame += 1
        t = self._frame
        factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        dt = frame_interval(frame.stamp, self._track.updated)
        predicted = self._track.predicted(frame.stamp, self.model.lower, self.model.upper)
        camera_before = self._reporting.settled_camera
        self._add_motion(factors, values, t, dt)
        self._renew_shared(factors, values, frame.stamp, dt, t, readings is not None)
        added = self._add_frame(factors, values, t, frame, readings, predicted, self._track.shift_px)
        objects = self._add_objects(factors, values, t, frame)
        self._update(factors, values, frame.stamp)
        moved = self._reacquire_moved_objects(frame, t, objects)
        reasons: list[str] = []
        rejected: list[int] = []
        if added is not None:
            marker_index, marker = added
            fit = marker.fit(self._window.isam.calculateEstimate())
            if self._track.length >= SETTLING_FRAMES:  # a young track's misfit is its own, not the detections'
                outliers = wrong_detections_in(fit, marker.observations, self.config)
                if outliers:
                    index = self._window.new_factor_index(marker_index)
                    marker = self._replace_marker(frame, t, marker, outliers, index)
                    fit, rejected = marker.fit(self._window.isam.calculateEstimate()), sorted(outliers)
            rms = np.sqrt(fit.chi2 / marker.rows)
            if rms > self.tracking.refit_rms_sigmas:
                lone = self._lone_estimate(frame, readings)
                if lone.status != FAILED and lone.residual_rms_px is not None and \
                        lone.residual_rms_px / self.config.marker_corner_sigma_px <= LONE_FIT_RMS_SIGMAS:
                    bumped = self.tracking.camera_motion == "static" and _places_camera(lone) and \
                        self._camera_moved(lone)
                    self._stop(keep_camera=not bumped)
                    return self._start(frame, readings, [BUMP_REASON if bumped else LOST_REASON])
                reasons.append(f"{MISFIT_REASON} {rms:.1f} sigma RMS, and the frame alone fits no better")
        if camera_before is not None and self._jumped(camera_before):
            # The image moved the settled camera in one frame further than it drifts: it was bumped, and
            # the track, which spread the bump over the joints as well, starts again from this frame.
            self._stop(keep_camera=False)
            return self._start(frame, readings, [BUMP_REASON])
        estimate = self._report(frame, t, reasons, added is not None, rejected)
        # A new static-camera segment leaves the old pose in the window tied to it by its walk alone;
        # condensed at once, it goes (iSAM2 re-eliminating it later met an indeterminate system). So
        # does a moved object's old pose.
        new_segment = self.tracking.camera_motion == "static" and self._segments.camera == t
        if new_segment or moved or frame.stamp - self._window.started_at >= self.tracking.lag_s:
            self._window = self._window.condensed(self._carried_forward(t))
        return estimate

    def _add_motion(self, factors, values, t: int, dt: float) -> None:
        tracking = self.tracking
        if tracking.motion_model == "random_walk":
            noise = gtsam.noiseModel.Isotropic.Sigma(1, tracking.joint_speed_rad_s * dt)
            for j in range(self._n):
                factors.add(gtsam.BetweenFactorDouble(keys.joint_key(j, t - 1), keys.joint_key(j, t), 0.0, noise))
            return
        for j in range(self._n):
            insert_double(values, keys.velocity_key(j, t), self._track.velocity[j])
        factors.add(make_constant_velocity_factor((self._joint_keys(t - 1), self._velocity_keys(t - 1)),
                                                  (self._joint_keys(t), self._velocity_keys(t)), dt,
                                                  tracking.acceleration_psd))

    def _renew_shared(self, factors, values, stamp: float, dt: float, t: int, has_readings: bool) -> None:
        """The moving camera's pose of frame t; the calibration at the first reading; and a new segment
        of the slowly walking shared variables when the current one is older than TrackerConfig.segment_s."""
        tracking = self.tracking
        if tracking.camera_motion == "moving":
            sigmas = np.concatenate([np.full(3, tracking.camera_speed_rad_s * dt), np.full(3, tracking.camera_speed_m_s * dt)])
            self._new_camera_segment(factors, values, t, sigmas)
        segments = self._segments
        if has_readings and segments.calibration is None:
            self._add_calibration(factors, values, t)
        elapsed = stamp - segments.started
        if elapsed < tracking.segment_s:
            return
        segments.started = stamp
        if tracking.camera_motion == "static":
            self._new_camera_segment(factors, values, t, np.sqrt(elapsed) * np.array(
                [tracking.camera_walk_rad] * 3 + [tracking.camera_walk_m] * 3))
        if segments.calibration is not None and segments.calibration != t:
            walk = gtsam.noiseModel.Isotropic.Sigma(1, tracking.calibration_walk_rad * np.sqrt(elapsed))
            old, new = self._calibration_keys(segments.calibration), self._calibration_keys(t)
            for before, after in zip(old, new):
                insert_double(values, after, self._window.estimate(before))
                factors.add(gtsam.BetweenFactorDouble(before, after, 0.0, walk))
            segments.calibration = t

    def _new_camera_segment(self, factors, values, t: int, sigmas: np.ndarray) -> None:
        previous = keys.camera_key(self._segments.camera)
        values.insert(keys.camera_key(t), gtsam.Pose3(self._camera_estimate()))
        factors.add(gtsam.BetweenFactorPose3(previous, keys.camera_key(t), gtsam.Pose3(),
                                             gtsam.noiseModel.Diagonal.Sigmas(sigmas)))
        self._segments.camera = t

    def _add_frame(self, factors, values, t: int, frame: TrackedFrame, readings, angles: np.ndarray,
                   shift: float) -> tuple[int, MarkerFactor] | None:
        """Frame t's variables (at `angles`) and factors; the marker factor with its position among
        `factors`, if boards were seen."""
        model, joint_keys = self.model, self._joint_keys(t)
        marker = add_frame_factors(factors, values, model, self._image(frame.observations), self._frame_keys(t),
                                   self.config, angles, shift)
        added = None if marker is None else (factors.size() - 1, marker)
        if readings is not None:
            segment = self._segments.calibration
            factors.add(make_reading_factor(joint_keys, self._offset_keys(segment), self._play_keys(segment), readings,
                                            self._sides, self._reading_sigmas(), self.tracking.encoder_huber_k))
        return added

    def _update(self, factors, values, stamp: float, remove: list[int] = ()) -> None:
        """One smoother update, and one more iteration if it moved a variable beyond its threshold; the
        shared variables stay at the tree's root."""
        self._window.update(factors, values, stamp, tuple(self._shared_keys()), list(remove))
        if self._window.moved_beyond():
            self._window.iterate()
        self._track.updated = stamp

    def _carried_forward(self, t: int) -> list[int]:
        """What the frames after t depend on: frame t's angles (and velocities) and the shared variables."""
        kept = list(self._joint_keys(t))
        if self.tracking.motion_model == "constant_velocity":
            kept += self._velocity_keys(t)
        return kept + self._shared_keys()

    def _replace_marker(self, frame: TrackedFrame, t: int, marker: MarkerFactor, outliers: set[int],
                        index: int) -> MarkerFactor:
        """The frame's marker factor (the smoother's factor `index`) replaced by one without `outliers`."""
        replacement = gtsam.NonlinearFactorGraph()
        marker = add_marker_factor(replacement, self.model, self._image(without_markers(marker.observations, outliers)),
                                   self._frame_keys(t), self.config)
        self._update(replacement, gtsam.Values(), frame.stamp, [index])
        return marker

    def _add_objects(self, factors, values, t: int, frame: TrackedFrame) -> list[tuple[str, int, ObjectFactor]]:
        """Each seen object's corner factor on its pose in the current stretch, a new stretch started
        from its boards for one not yet tracked; (name, position among `factors`, factor) each."""
        added = []
        for name, (spec, observations) in sorted(frame.objects.items()):
            track = self._objects.get(name)
            if track is None:
                entry = self._started_object(values, t, spec, observations)
            else:
                marker = object_marker_factor(observations, track.key, self._frame_keys(t), self._image([]).camera_matrix,
                                              self.config)
                entry = ObjectFactor(spec, track.key, marker, track.rival_base_T_object)
            factors.add(entry.marker.factor)
            added.append((name, factors.size() - 1, entry))
        return added

    def _started_object(self, values, t: int, spec: ObjectSpec, observations: list[BoardObservation]) -> ObjectFactor:
        """A new static stretch of the object: its pose from its boards through the current camera."""
        if spec.name not in self._object_names:
            self._object_names.append(spec.name)
        stretch = self._object_stretches.get(spec.name, 0)
        self._object_stretches[spec.name] = stretch + 1
        key = keys.object_key(self._object_names.index(spec.name), stretch)
        frame_keys = self._frame_keys(t)
        context = gtsam.Values()  # what the starts are judged against: the camera, shift and focal now
        context.insert(frame_keys.camera, values.atPose3(frame_keys.camera) if values.exists(frame_keys.camera)
                       else gtsam.Pose3(self._camera_estimate()))
        for extra in (frame_keys.shift, frame_keys.focal):
            if extra is not None:
                insert_double(context, extra, values.atDouble(extra) if values.exists(extra) else
                              self._window.estimate(extra))
        entry = started_object(context, spec, observations, key, frame_keys, self._image([]).camera_matrix, self.config)
        values.insert(key, context.atPose3(key))
        self._objects[spec.name] = _ObjectTrack(key, entry.rival_base_T_object)
        return entry

    def _reacquire_moved_objects(self, frame: TrackedFrame, t: int, added: list[tuple[str, int, ObjectFactor]]) -> bool:
        """Objects whose corners no longer fit their stretch's pose have moved: each gets a new
        stretch from this frame's boards, its factor moved there. Whether any moved."""
        if not added:
            return False
        estimate = self._window.isam.calculateEstimate()
        moved = [(name, position, entry) for name, position, entry in added
                 if np.sqrt(entry.marker.chi2(estimate) / entry.marker.rows) > self.tracking.refit_rms_sigmas]
        if not moved:
            return False
        factors, values, removed = gtsam.NonlinearFactorGraph(), gtsam.Values(), []
        for name, position, entry in moved:
            removed.append(self._window.new_factor_index(position))
            started = self._started_object(values, t, entry.spec, entry.marker.observations)
            factors.add(started.marker.factor)
        self._update(factors, values, frame.stamp, removed)
        return True

    def _camera_moved(self, lone: FrameEstimate) -> bool:
        """Whether the lone solve's camera is further from the track's than their covariances allow."""
        tracked = gtsam.Pose3(self._camera_estimate())
        difference = gtsam.Pose3.Logmap(tracked.inverse() * gtsam.Pose3(lone.base_T_camera))
        tracked_covariance = self._window.isam.marginalCovariance(keys.camera_key(self._segments.camera))
        covariance = lone.camera_covariance + tracked_covariance
        distance = float(np.sqrt(difference @ np.linalg.solve(regularised(covariance), difference)))
        return distance > self.tracking.bump_mahalanobis

    # -------------------------------------------------------------- reading the state

    def _report(self, frame: TrackedFrame, t: int, reasons: list[str], seen: bool, rejected: list[int]
                ) -> FrameEstimate:
        smoother, names, track = self._window.isam, self.model.joint_names, self._track
        joint_keys = self._joint_keys(t)
        camera_key = keys.camera_key(self._segments.camera)
        calibration_segment = self._segments.calibration
        reported = [*joint_keys, camera_key]
        if self._estimate_focal:
            reported.append(keys.focal_key())
        if calibration_segment is not None:
            reported += list(self._calibration_keys(calibration_segment))
        seen_objects = {name: self._objects[name] for name in frame.objects if name in self._objects}
        reported += [track.key for track in seen_objects.values()]
        # One joint marginal of everything reported: they all sit in the root clique (window_smoother),
        # and one query costs what each single one would.
        marginal = self._window.joint_covariance(reported)
        row = dict(zip(reported, np.cumsum([0] + [keys.dimension(k) for k in reported])))
        camera = slice(row[camera_key], row[camera_key] + 6)

        def sigma(key: int) -> float:
            return float(np.sqrt(max(marginal[row[key], row[key]], 0.0)))

        angles = np.array([smoother.calculateEstimateDouble(k) for k in joint_keys])
        sigmas = np.array([sigma(k) for k in joint_keys])
        if self.tracking.motion_model == "constant_velocity":
            track.velocity = np.array([smoother.calculateEstimateDouble(k) for k in self._velocity_keys(t)])
        elif track.length:
            track.velocity = (angles - track.angles) / frame_interval(frame.stamp, track.stamp)
        track.angles, track.stamp = angles, frame.stamp
        track.length += 1
        camera_matrix = self._image([]).camera_matrix.copy()
        estimate = FrameEstimate(OK, list(reasons), joints=dict(zip(names, angles.tolist())),
                                 joint_sigmas=dict(zip(names, sigmas.tolist())),
                                 base_T_camera=self._camera_estimate(),
                                 camera_covariance=marginal[camera, camera],
                                 camera_matrix=camera_matrix, boards=[o.board.name for o in frame.observations],
                                 rejected_markers=rejected, smoothed=True,
                                 lag_s=self.tracking.lag_s, predicted=not seen)
        settled = np.sqrt(np.trace(estimate.camera_covariance[3:, 3:])) <= CAMERA_SETTLED_M
        self._reporting.settled_camera = estimate.base_T_camera if settled and self.tracking.camera_motion == "static" \
            else None
        if self._estimate_focal:
            camera_matrix[0, 0] = camera_matrix[1, 1] = smoother.calculateEstimateDouble(keys.focal_key())
            estimate.focal_sigma_px = sigma(keys.focal_key())
        if seen and self.config.model_corner_shift:
            track.shift_px = estimate.corner_shift_px = smoother.calculateEstimateDouble(keys.shift_key(t))
        if calibration_segment is not None:
            offset_keys, play_keys = self._offset_keys(calibration_segment), self._play_keys(calibration_segment)
            estimate.offsets = dict(zip(names, [smoother.calculateEstimateDouble(k) for k in offset_keys]))
            estimate.offset_sigmas = dict(zip(names, [sigma(k) for k in offset_keys]))
            estimate.play = dict(zip(names, [smoother.calculateEstimateDouble(k) for k in play_keys]))
            estimate.play_sigmas = dict(zip(names, [sigma(k) for k in play_keys]))
        estimate.objects = {name: located_object(smoother.calculateEstimatePose3(track.key).matrix(),
                                                 marginal[row[track.key]:row[track.key] + 6,
                                                          row[track.key]:row[track.key] + 6],
                                                 frame.objects[name][1], track.rival_base_T_object, key=track.key)
                            for name, track in seen_objects.items()}
        judge_smoothed(estimate, self.model, self.config, angles, sigmas, calibration_segment is not None,
                       self._estimate_focal)
        return estimate

    def _jumped(self, before: np.ndarray) -> bool:
        after = self._camera_estimate()
        turn = rotation_angle(before[:3, :3].T @ after[:3, :3])
        return bool(np.linalg.norm(after[:3, 3] - before[:3, 3]) > self.tracking.camera_jump_m or
                    turn > self.tracking.camera_jump_rad)

    def _camera_estimate(self) -> np.ndarray:
        return self._window.estimate(keys.camera_key(self._segments.camera)).matrix()

    # -------------------------------------------------------------- keys

    @property
    def _estimate_focal(self) -> bool:
        return self.camera is None

    def _image(self, observations: list[BoardObservation]) -> ImageData:
        if self.camera is not None:
            return ImageData(observations, self.camera.camera_matrix)
        focal = self._carried.focal or float(max(self.image_size))
        return ImageData(observations, CameraIntrinsics.pinhole(focal, *self.image_size).camera_matrix, True)

    def _frame_keys(self, t: int) -> FrameKeys:
        return FrameKeys(keys.camera_key(self._segments.camera), self._joint_keys(t),
                         keys.shift_key(t) if self.config.model_corner_shift else None,
                         keys.focal_key() if self._estimate_focal else None)

    def _joint_keys(self, t: int) -> tuple[int, ...]:
        return tuple(keys.joint_key(j, t) for j in range(self._n))

    def _velocity_keys(self, t: int) -> tuple[int, ...]:
        return tuple(keys.velocity_key(j, t) for j in range(self._n))

    def _offset_keys(self, segment: int) -> tuple[int, ...]:
        return tuple(keys.offset_key(j, segment) for j in range(self._n))

    def _reading_sigmas(self) -> np.ndarray:
        tracking = self.tracking
        return unknown_side_sigmas(self._sides, self._play_side.unknown_frames, tracking.reading_at_stop_sigma_rad,
                                   tracking.play_spread_rad)

    def _play_keys(self, segment: int) -> tuple[int, ...]:
        return tuple(keys.play_key(j, segment) for j in range(self._n))

    def _calibration_keys(self, segment: int) -> tuple[int, ...]:
        return (*self._offset_keys(segment), *self._play_keys(segment))

    def _shared_keys(self) -> list[int]:
        out = [keys.camera_key(self._segments.camera)]
        if self._estimate_focal:
            out.append(keys.focal_key())
        if self._segments.calibration is not None:
            out += self._calibration_keys(self._segments.calibration)
        return out + [track.key for track in self._objects.values()]


def _places_camera(lone: FrameEstimate) -> bool:
    """Whether a lone solve fixes the camera well enough to say it moved."""
    sigmas = np.sqrt(np.maximum(np.diag(lone.camera_covariance), 0.0))
    return bool(np.all(sigmas[:3] <= BUMP_CAMERA_SIGMA[0]) and np.all(sigmas[3:] <= BUMP_CAMERA_SIGMA[1]))


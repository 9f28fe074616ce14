"""Smoothing a recording: the causal pass over its frames as they come, then the batch solve.

`EpisodeSmoother.add` takes the frames in order: each is detected, searched again where the
track expects markers (guided detection) and run through the fixed-lag tracker, the same filter
as `fidex serve`'s; what the batch needs of it is kept (its observations and readings, the
track's estimate as a starting point), never the image. `finish` then solves every frame with
all the others (fidex_graph.solve.batch), or returns the causal estimates with `causal=True`.

Readings come in radians in fidex's convention (true = reading + offset - play * side), or in
the recording's own units (a LeRobot dataset's `observation.state`): then the tracker runs on
vision alone, a motor map is fitted from its angles (fidex_graph.solve.motor_map), and the batch solve
refines the map's scales and offsets with everything else.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fidex_graph.solve import batch, batch_windows, motor_map
from fidex_graph.vision.board_observation import BoardObservation
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.solve.estimator import FAILED, FrameEstimate
from fidex_graph.solve.pipeline import FrameResult, ImageObservations, TrackingPipeline
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robots import Robot
from fidex_graph.solve.policy import CAMERA_SETTLED_M, unseen_joints
from fidex_graph.solve.tracker import BUMP_REASON, MISFIT_REASON, FixedLagTracker, TrackedFrame
from fidex_graph.graph.reading_model import gravity_sides, held_by_gravity, play_sides

READING_UNITS = ("rad", "dataset")
KNOWN_SCALE_SHARE = 1e-6  # a scale taken as exactly a degree keeps this share of itself as its sigma
MAPPED_OFFSET_SIGMA_RAD = float(np.radians(2.0))  # a motor map's offset, started from for the batch
REFIT_SCALE_SHARE = 0.05


@dataclass(frozen=True)
class SmoothingOptions:
    causal: bool = False  # the tracker's causal estimates only, no batch solve
    reading_units: str | None = "rad"  # "rad", "dataset" (a motor map is fitted), None: no readings
    # A longer recording is solved in windows of at most this many frames (batch_windows), each frame adding
    # ~0.13 MB to the batch's peak memory (docs/smooth.md, "The batch at scale"): 600, 20 s at 30 fps.
    window_frames: int = 600
    guided: bool = True  # guided detection in the causal pass

    def __post_init__(self):
        if self.reading_units not in (*READING_UNITS, None):
            raise ValueError(f"reading_units must be one of {READING_UNITS} or None")
        if self.window_frames < 10:
            raise ValueError("window_frames must be >= 10")


@dataclass
class SmoothedEpisode:
    estimates: list[FrameEstimate]  # one per frame, in order
    causal: list[FrameEstimate]  # the tracker's, one per frame
    results: list[FrameResult]  # the causal pass's, with detection counts and timings
    stamps: list[float]
    readings: np.ndarray | None  # (T, n), the recording's units, NaN where a frame had none
    calibration: batch.ReadingModel | None
    cameras: dict[int, tuple[np.ndarray, np.ndarray]]  # segment -> (base_T_camera, covariance)
    motor_map: list[motor_map.JointMap | None] | None
    segments: list[int] = field(default_factory=list)  # each frame's camera segment
    observations: list[list[BoardObservation]] = field(default_factory=list)  # each frame's, guided markers included
    camera: CameraIntrinsics | None = None  # the intrinsics used; None: the focal length was estimated
    image_size: tuple[int, int] = (0, 0)
    held_by_gravity: np.ndarray | None = None  # (n,) bool: joints whose play's side gravity gives, not the motion
    batch_iterations: int = 0  # the batch's Levenberg-Marquardt iterations, every solve's
    batch_phases_ms: dict[str, float] = field(default_factory=dict)  # its CPU time by phase (batch.BatchResult)


class EpisodeSmoother:
    def __init__(self, robot: Robot, camera: CameraIntrinsics | None, image_size: tuple[int, int],
                 options: SmoothingOptions = SmoothingOptions(), config: EstimatorConfig | None = None,
                 tracking: TrackerConfig = TrackerConfig(), objects: Sequence[ObjectSpec] = ()):
        self.robot, self.camera, self.image_size = robot, camera, image_size
        self._pipeline = TrackingPipeline(robot, camera, image_size, config, tracking, guided=options.guided,
                                          objects=objects)
        self.options, self.config, self.tracking = options, self._pipeline.config, tracking
        self._results: list[FrameResult] = []
        self._observations, self._stamps, self._readings, self._segments = [], [], [], []
        self._objects: list[dict] = []  # per frame: name -> (spec, observations) of the objects seen
        self._segment = 0

    def observe(self, image: np.ndarray) -> ImageObservations:
        """The first pass's detections of an image: may run ahead of `add`, in another thread."""
        return self._pipeline.observe(image)

    def add(self, image: np.ndarray, stamp: float, readings: np.ndarray | None,
            seen: ImageObservations | None = None) -> FrameResult:
        """One frame captured at `stamp` (s), after every frame before it; `seen` its `observe`."""
        names = self.robot.model.joint_names
        in_rad = self.options.reading_units == "rad" and readings is not None
        result = self._pipeline.track(image, stamp, seen if seen is not None else self.observe(image),
                                      dict(zip(names, readings.tolist())) if in_rad else None)
        if BUMP_REASON in result.estimate.reasons:
            self._segment += 1
        self._results.append(result)
        self._observations.append(self._pipeline.last_observations)
        self._objects.append(self._pipeline.last_objects)
        self._stamps.append(stamp)
        self._readings.append(np.full(len(names), np.nan) if readings is None else np.asarray(readings, float))
        self._segments.append(self._segment)
        return result

    def finish(self) -> SmoothedEpisode:
        causal = [r.estimate for r in self._results]
        readings = np.array(self._readings) if self.options.reading_units is not None and self._readings else None
        if readings is not None and not np.isfinite(readings).any():
            readings = None
        episode = SmoothedEpisode(list(causal), causal, self._results, self._stamps, readings, None, {}, None,
                                  self._segments, self._observations, self.camera, self.image_size)
        started = [k for k, e in enumerate(causal) if e.status != FAILED]
        if self.options.causal or not started:
            return episode
        maps = None
        if readings is not None and self.options.reading_units == "dataset":
            maps = self._motor_map(causal, readings)
        frames = self._batch_frames(causal, readings, maps)
        calibration = self._calibration_prior(maps) if readings is not None else _no_readings(len(self.robot.model.joints))
        held = self._held_by_gravity(causal, readings, calibration) if readings is not None else None
        solved = self._solve(frames, calibration, held)
        episode.held_by_gravity = held
        episode.estimates = solved.estimates
        episode.calibration, episode.cameras = solved.calibration, solved.cameras
        episode.batch_iterations, episode.batch_phases_ms = solved.iterations, solved.phases_ms
        if maps is not None and solved.calibration is not None:
            episode.motor_map = _refined(maps, solved.calibration)
        return episode

    # -------------------------------------------------------------- the batch

    def _motor_map(self, causal: list[FrameEstimate], readings: np.ndarray) -> list[motor_map.JointMap | None]:
        names = self.robot.model.joint_names
        angles = np.array([[e.joints.get(n, np.nan) for n in names] for e in causal])
        sigmas = np.array([[e.joint_sigmas.get(n, np.inf) for n in names] for e in causal])
        # LeRobot records the gripper in percent of its range, the other joints in one unit.
        free_scale = np.array([name == self.robot.facts.gripper_joint for name in names])
        return motor_map.fit(angles, sigmas, readings, self._trusted(causal), free_scale)

    def _trusted(self, causal: list[FrameEstimate]) -> np.ndarray:
        """(T, n): the causal angles vision vouches for. A frame whose camera has not settled or whose
        corners the track cannot fit says little about any joint; a joint no seen board moves, or one at
        a limit (whose hinge factor makes its sigma small whatever the image says), nothing."""
        model, config = self.robot.model, self.config
        out = np.zeros((len(causal), len(model.joints)), bool)
        for k, (estimate, observations) in enumerate(zip(causal, self._observations)):
            if estimate.status == FAILED or estimate.predicted or estimate.camera_covariance is None or \
                    np.sqrt(np.trace(estimate.camera_covariance[3:, 3:])) > CAMERA_SETTLED_M or \
                    any(r.startswith(MISFIT_REASON) for r in estimate.reasons):
                continue
            angles = np.array([estimate.joints[n] for n in model.joint_names])
            inside = (angles > model.lower + config.at_limit_margin_rad) & (angles < model.upper - config.at_limit_margin_rad)
            out[k] = inside & ~unseen_joints(model, observations)
        return out

    def _batch_frames(self, causal, readings, maps) -> list[batch.BatchFrame]:
        """What the batch needs of each frame. A frame before the track started starts where it did; a
        mapped joint whose causal angle vision does not vouch for starts at its mapped reading."""
        names = self.robot.model.joint_names
        first = next(e for e in causal if e.status != FAILED)
        trusted = self._trusted(causal) if maps is not None else None
        frames, previous = [], first
        for k, estimate in enumerate(causal):
            start = estimate if estimate.status != FAILED else previous
            previous = start
            angles = np.array([start.joints[n] for n in names])
            frame_readings = None
            if readings is not None:
                frame_readings = readings[k].copy()
                if maps is not None:  # readings of joints without a map say nothing the batch can use
                    frame_readings[[m is None for m in maps]] = np.nan
                    for j, joint_map in enumerate(maps):
                        if joint_map is not None and not trusted[k, j] and np.isfinite(frame_readings[j]):
                            angles[j] = joint_map.angle(frame_readings[j])
                if not np.isfinite(frame_readings).any():
                    frame_readings = None
            # The objects the causal pass located in this frame, on the pose of the stretch it put them in.
            objects = {name: (self._objects[k][name][1], located.key, located.base_T_object)
                       for name, located in estimate.objects.items() if name in self._objects[k]}
            frames.append(batch.BatchFrame(self._stamps[k], self._observations[k], frame_readings,
                                           self.robot.model.within_limits(angles), start.base_T_camera,
                                           start.camera_covariance, self._segments[k], objects))
        return frames

    def _calibration_prior(self, maps) -> batch.ReadingModel:
        n = len(self.robot.model.joints)
        config, tracking = self.config, self.tracking
        play, play_sigma = np.full(n, tracking.play_prior_rad), np.full(n, tracking.play_prior_sigma_rad)
        if maps is None:
            return batch.ReadingModel(np.asarray(config.offset_prior_mean_rad, float),
                                      np.asarray(config.offset_prior_sigma_rad, float), play, play_sigma)
        scales = np.array([m.scale if m else 1.0 for m in maps])
        offsets = np.array([m.offset_rad if m else 0.0 for m in maps])
        play = np.array([play[j] if m is None or m.play_rad is None else m.play_rad for j, m in enumerate(maps)])
        # Offsets known to the fit's play; unmapped joints take no readings, their priors only keep them defined.
        # A scale in degrees is exact (LeRobot turns 4096 ticks a turn into 360 degrees): held there.
        share = np.array([KNOWN_SCALE_SHARE if m is not None and m.units == motor_map.DEGREES else
                          batch.SCALE_PRIOR_SHARE for m in maps])
        return batch.ReadingModel(offsets, np.where([m is not None for m in maps], MAPPED_OFFSET_SIGMA_RAD, 1.0),
                                  play, play_sigma, scales, np.maximum(np.abs(scales) * share, 1e-12))

    def _held_by_gravity(self, causal: list[FrameEstimate], readings: np.ndarray,
                         calibration: batch.ReadingModel) -> np.ndarray:
        """(n,) bool: the joints whose readings follow gravity's sides, judged on angles from vision
        alone (a pass with the readings bends its angles to the readings' own model of the sides)."""
        model, names = self.robot.model, self.robot.model.joint_names
        if self.options.reading_units != "rad":
            vision = causal  # the causal pass did not use the readings
        else:
            tracker = FixedLagTracker(model, self.camera, self.image_size, self.config, self.tracking)
            vision = [tracker.update(TrackedFrame(stamp, observations, None))
                      for stamp, observations in zip(self._stamps, self._observations)]
        angles = np.array([[e.joints.get(n, np.nan) for n in names] for e in vision])
        angles = np.where(self._trusted(vision), angles, np.nan)
        scales = np.ones(len(names)) if calibration.scales is None else calibration.scales
        unit, tracking = np.abs(scales), self.tracking
        motion = np.sign(scales) * play_sides(readings, tracking.moving_reading_rad / unit,
                                              tracking.play_crossed_rad / unit)[0]
        gravity = gravity_sides(model, np.where(np.isfinite(angles), angles, 0.0))
        return held_by_gravity(motion, gravity, angles - scales * readings)

    def _solve(self, frames: list[batch.BatchFrame], calibration: batch.ReadingModel,
               held: np.ndarray | None) -> batch.BatchResult:
        """One solve over the whole recording, or beyond window_frames the same in windows (memory stays flat)."""
        model, options = self.robot.model, self.options
        if len(frames) <= options.window_frames:
            return batch.solve(model, frames, self.camera, self.image_size, calibration, self.config, self.tracking,
                               held_by_gravity=held)
        return batch_windows.solve(model, frames, self.camera, self.image_size, calibration, self.config,
                                   self.tracking, held, options.window_frames)


def _no_readings(n: int) -> batch.ReadingModel:
    return batch.ReadingModel(np.zeros(n), np.ones(n), np.zeros(n), np.ones(n))


def _refined(maps: list[motor_map.JointMap | None], calibration: batch.ReadingModel) -> list[motor_map.JointMap | None]:
    """The fitted maps with the batch's scales and offsets (and their sigmas and the play). A joint
    whose scale the batch moved by more than REFIT_SCALE_SHARE from the line most frames agreed on
    gets no map: the solve went where the frames do not (a track lost for long), and its sigmas
    would say nothing of that."""
    out = []
    for j, m in enumerate(maps):
        if m is None or abs(calibration.scales[j] / m.scale - 1) > REFIT_SCALE_SHARE:
            out.append(None)
            continue
        out.append(motor_map.JointMap(float(calibration.scales[j]), float(calibration.offsets[j]),
                                      float(calibration.scale_sigmas[j]), float(calibration.offset_sigmas[j]),
                                      float(calibration.play[j]), m.frames, m.units))
    return out

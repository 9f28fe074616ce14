"""A recording too long for one batch solve (fidex_graph.solve.batch), solved in windows that add up
to the one solve: every frame solved once, each piece of information counted once.

1. The keyframes (every stride-th frame, as many as a window holds) are solved as one batch: the
   variables every frame shares (the reading model, each static camera) from across the whole
   recording, and a warm start for the keyframes' own states.
2. The recording is cut into consecutive windows that do not overlap. Each is solved with the
   shared variables started at the keyframe solution and held by a prior that carries what the
   frames *outside* the window say of them: the keyframes' information less the prior, scaled from
   the keyframes to the frames outside (a window's own frames enter the graph themselves, so the
   keyframe posterior as a prior would count them twice). Its first frame gets what the window
   before says of it (that window's last frame, widened by the motion model over the interval), as
   the motion factor between them would in one solve.
3. The shared variables reported are the windows' own information fused (information form, about
   the keyframe solution): the prior once, each window's data once.

Approximations, all in the direction of a wider answer: a shared block's information from outside a
window is the keyframes' per frame (frames of one view alike), the shared blocks are fused one by
one (their cross-covariances dropped), and the frames just before a window boundary see the
frames after it only through that window's shared variables.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import gtsam
import numpy as np

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.graph.reading_model import ReadingModel
from fidex_graph.graph.temporal_factors import frame_interval
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.solve import batch
from fidex_graph.solve.estimator import FrameEstimate
from fidex_graph.solve.policy import borrowed_camera_covariance, borrowed_focal_sigma, regularised
from fidex_graph.vision.camera import CameraIntrinsics


def solve(model: RobotModel, frames: list[batch.BatchFrame], camera: CameraIntrinsics | None,
          image_size: tuple[int, int], calibration: ReadingModel, config: EstimatorConfig, tracking: TrackerConfig,
          held_by_gravity: np.ndarray | None, window_frames: int) -> batch.BatchResult:
    """batch.solve's answer for `frames`, solved in windows of at most `window_frames` (see the module)."""
    stride = math.ceil(len(frames) / window_frames)
    keyframe_frames = frames[::stride]
    keyframes = batch.solve(model, keyframe_frames, camera, image_size, calibration, config, tracking,
                            held_by_gravity=held_by_gravity)
    fusion = _Fusion(calibration, keyframes, frames, keyframe_frames, tracking.camera_motion == "static", image_size)
    count = math.ceil(len(frames) / window_frames)
    edges = np.linspace(0, len(frames), count + 1).round().astype(int)
    solves, entry = [keyframes], None
    for begin, end in zip(edges[:-1], edges[1:]):
        window = [_warm(frames[k], keyframes.estimates[k // stride], model) if k % stride == 0 else frames[k]
                  for k in range(begin, end)]
        calibration_prior, outside = fusion.priors(window, entry)
        solved = batch.solve(model, window, camera, image_size, calibration_prior or calibration, config, tracking,
                             held_by_gravity, outside)
        fusion.add(solved, calibration_prior, outside)
        solves.append(solved)
        if end < len(frames):
            entry = _entry(solved.estimates[-1], model, tracking,
                           frame_interval(frames[end].stamp, frames[end - 1].stamp))
    return _fused_result(model, solves, fusion)


def _fused_result(model: RobotModel, solves: list[batch.BatchResult], fusion: "_Fusion") -> batch.BatchResult:
    """The windows' frames (solves[1:]) with the fused shared variables, and what every solve cost."""
    estimates = [e for solved in solves[1:] for e in solved.estimates]
    shared, focal = fusion.calibration(), fusion.focal()
    for estimate in estimates:
        if shared is not None:
            _report_calibration(estimate, model, shared)
        if focal is not None:  # one focal length for the recording, as one solve gives
            estimate.camera_matrix[0, 0] = estimate.camera_matrix[1, 1] = focal[0]
            estimate.focal_sigma_px = focal[1]
    cameras: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for solved in solves[1:]:  # the last pose of each segment (a moving camera's), then the fused static ones
        cameras.update(solved.cameras)
    cameras.update(fusion.cameras())
    phases_ms: dict[str, float] = {}
    for solved in solves:
        for phase, ms in solved.phases_ms.items():
            phases_ms[phase] = phases_ms.get(phase, 0.0) + ms
    return batch.BatchResult(estimates, shared, cameras, sum(s.iterations for s in solves),
                             sum(s.solve_ms for s in solves), phases_ms)


def _warm(frame: batch.BatchFrame, solved: FrameEstimate, model: RobotModel) -> batch.BatchFrame:
    """A keyframe started from the keyframe solve's state instead of the causal pass's."""
    return dataclasses.replace(frame, start_angles=np.array([solved.joints[n] for n in model.joint_names]))


def _entry(last: FrameEstimate, model: RobotModel, tracking: TrackerConfig, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """What a window's last frame says of the next frame's joints: (angles, sigmas) rad, its sigmas
    widened by the random walk over `dt` (s); under a constant-velocity model, whose velocities a
    window does not hand on, that walk is looser than the model's and so still safe."""
    names = model.joint_names
    sigmas = np.array([last.joint_sigmas[n] for n in names])
    return np.array([last.joints[n] for n in names]), np.hypot(sigmas, tracking.joint_speed_rad_s * dt)


def _report_calibration(estimate: FrameEstimate, model: RobotModel, shared: ReadingModel) -> None:
    names = model.joint_names
    estimate.offsets = dict(zip(names, shared.offsets.tolist()))
    estimate.offset_sigmas = dict(zip(names, shared.offset_sigmas.tolist()))
    estimate.play = dict(zip(names, shared.play.tolist()))
    estimate.play_sigmas = dict(zip(names, shared.play_sigmas.tolist()))


def _information(covariance: np.ndarray) -> np.ndarray:
    return np.linalg.inv(regularised(covariance))


def _positive(matrix: np.ndarray) -> np.ndarray:
    """The positive semidefinite part of a symmetric matrix (an information difference that
    linearisation left slightly indefinite)."""
    values, vectors = np.linalg.eigh(0.5 * (matrix + matrix.T))
    return (vectors * np.maximum(values, 0.0)) @ vectors.T


class _Fusion:
    """The shared variables' priors for each window and, from the windows' solutions, their fusion.

    Every block is written in coordinates about the keyframe solution (a vector's difference, a
    pose's Logmap(keyframe^-1 pose)): prior information Λ0 at δ0, the keyframes' information per
    keyframe i; a window's prior Λ0 + outside · i at 0; its solution Λw at δw. The fused block is
    Λ = Λ0 + Σ (Λw − prior_w), Λ δ = Λ0 δ0 + Σ Λw δw.
    """

    def __init__(self, prior: ReadingModel, keyframes: batch.BatchResult, frames: list[batch.BatchFrame],
                 keyframe_frames: list[batch.BatchFrame], static: bool, image_size: tuple[int, int]):
        self.keyframes, self.frames = keyframes, len(frames)
        self.segment_frames = Counter(f.camera_segment for f in frames)
        self.blocks: dict[object, dict] = {}
        if keyframes.calibration is not None:
            mean, covariance = prior.mean_and_covariance()
            centre, solved = keyframes.calibration.mean_and_covariance()
            self._start("calibration", mean - centre, _information(covariance), _information(solved),
                        len(keyframe_frames), len(frames))
        if _focal(keyframes) is not None:  # the batch's guess and prior when the intrinsics are unknown
            guess, (focal, sigma) = float(max(image_size)), _focal(keyframes)
            self._start("focal", np.array([guess - focal]), np.array([[borrowed_focal_sigma(guess, None) ** -2.0]]),
                        np.array([[sigma ** -2.0]]), len(keyframe_frames), len(frames))
        if not static:
            return
        for segment, (pose, covariance) in keyframes.cameras.items():
            start = batch.surest_camera(keyframe_frames, segment)
            prior_pose = gtsam.Pose3(start.start_base_T_camera)
            self._start(segment, gtsam.Pose3(pose).localCoordinates(prior_pose),
                        _information(borrowed_camera_covariance(start.start_camera_covariance)),
                        _information(covariance), sum(f.camera_segment == segment for f in keyframe_frames),
                        self.segment_frames[segment])

    def _start(self, block, delta0: np.ndarray, prior: np.ndarray, solved: np.ndarray, keyframes: int,
               frames: int) -> None:
        self.blocks[block] = {"prior": prior, "per_frame": _positive(solved - prior) / max(keyframes, 1),
                              "frames": frames, "information": prior.copy(), "vector": prior @ delta0}

    def _window_information(self, block, outside: int) -> np.ndarray:
        entry = self.blocks[block]
        return entry["prior"] + outside * entry["per_frame"]

    def priors(self, window: list[batch.BatchFrame],
               entry: tuple[np.ndarray, np.ndarray] | None) -> tuple[ReadingModel | None, batch.Outside]:
        """A window's reading-model prior (None: no readings) and what the rest of the recording says,
        each shared block's from the frames outside the window. A camera segment too short to hold a
        keyframe keeps the causal pass's prior (and its window's pose)."""
        outside = self.frames - len(window)
        in_window = Counter(f.camera_segment for f in window)
        cameras = {segment: self.camera_prior(segment, self.segment_frames[segment] - frames)
                   for segment, frames in in_window.items() if segment in self.blocks}
        focal = self.focal_prior(outside) if "focal" in self.blocks else None
        return self.calibration_prior(outside), batch.Outside(cameras, entry, focal)

    def calibration_prior(self, outside: int) -> ReadingModel | None:
        """The reading model's prior for a window with `outside` frames of the recording beyond it."""
        solved = self.keyframes.calibration
        if solved is None:
            return None
        covariance = np.linalg.inv(self._window_information("calibration", outside))
        return _reading_model(solved, solved.mean_and_covariance()[0], covariance)

    def camera_prior(self, segment: int, outside: int) -> tuple[np.ndarray, np.ndarray]:
        return self.keyframes.cameras[segment][0], np.linalg.inv(self._window_information(segment, outside))

    def focal_prior(self, outside: int) -> tuple[float, float]:
        return _focal(self.keyframes)[0], float(self._window_information("focal", outside)[0, 0] ** -0.5)

    def add(self, solved: batch.BatchResult, calibration_prior: ReadingModel | None, outside: batch.Outside) -> None:
        """A window's solution: its information beyond its prior, at its solution, into the fusion."""
        if solved.calibration is not None and calibration_prior is not None:
            mean, covariance = solved.calibration.mean_and_covariance()
            self._fold("calibration", mean - calibration_prior.mean_and_covariance()[0], covariance,
                       calibration_prior.mean_and_covariance()[1])
        if outside.focal is not None:
            focal, sigma = _focal(solved)
            self._fold("focal", np.array([focal - outside.focal[0]]), np.array([[sigma ** 2]]),
                       np.array([[outside.focal[1] ** 2]]))
        for segment, (prior_pose, prior_covariance) in outside.cameras.items():
            pose, covariance = solved.cameras[segment]
            self._fold(segment, gtsam.Pose3(prior_pose).localCoordinates(gtsam.Pose3(pose)), covariance,
                       prior_covariance)

    def _fold(self, block, delta: np.ndarray, covariance: np.ndarray, prior_covariance: np.ndarray) -> None:
        entry, information = self.blocks[block], _information(covariance)
        entry["information"] = entry["information"] + information - _information(prior_covariance)
        entry["vector"] = entry["vector"] + information @ delta

    def _fused(self, block) -> tuple[np.ndarray, np.ndarray]:
        """(delta about the keyframe solution, covariance) of a block: the windows' estimates weighed by
        their information; the covariance that of the prior and every frame at the keyframes' information
        per frame. The windows' own marginal informations are not added up for it: each holds, through
        the other shared blocks it is correlated with (a focal length with the camera's distance), some
        of the outside information its window's priors carried, so their sum would count that again."""
        entry = self.blocks[block]
        delta = np.linalg.solve(regularised(_positive(entry["information"])), entry["vector"])
        return delta, np.linalg.inv(self._window_information(block, entry["frames"]))

    def calibration(self) -> ReadingModel | None:
        solved = self.keyframes.calibration
        if solved is None:
            return None
        delta, covariance = self._fused("calibration")
        return _reading_model(solved, solved.mean_and_covariance()[0] + delta, covariance)

    def focal(self) -> tuple[float, float] | None:
        if "focal" not in self.blocks:
            return None
        delta, covariance = self._fused("focal")
        return _focal(self.keyframes)[0] + float(delta[0]), float(np.sqrt(covariance[0, 0]))

    def cameras(self) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """The static cameras' fused poses (none for a moving camera)."""
        out = {}
        for segment, (pose, _) in self.keyframes.cameras.items():
            if segment not in self.blocks:
                continue
            delta, covariance = self._fused(segment)
            out[segment] = (gtsam.Pose3(pose).retract(delta).matrix(), covariance)
        return out


def _focal(solved: batch.BatchResult) -> tuple[float, float] | None:
    """(focal length, sigma) px of a solve that estimated it, else None."""
    first = solved.estimates[0]
    return None if first.focal_sigma_px is None else (float(first.camera_matrix[0, 0]), first.focal_sigma_px)


def _reading_model(like: ReadingModel, mean: np.ndarray, covariance: np.ndarray) -> ReadingModel:
    """A reading model shaped as `like` (with or without scales) at `mean` with `covariance`."""
    n = len(like.offsets)
    sigmas = np.sqrt(np.maximum(np.diag(covariance), 0.0))
    scaled = like.scales is not None
    return ReadingModel(mean[:n], sigmas[:n], mean[n:2 * n], sigmas[n:2 * n], mean[2 * n:] if scaled else None,
                        sigmas[2 * n:] if scaled else None, covariance, like.gravity_sided)

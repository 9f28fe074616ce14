"""The tracking table of `fidex bench`: each frame alone, the fixed-lag smoother and the batch.

Recordings of the simulated arm (fidex.service.sim.recorder): a waypoint trajectory driven
through the miscalibrated servos with their play and yield, 30 frames a second of simulated
time, the base board covered for a stretch, then the link board seen best, then the camera
bumped. Every method gets the same images and readings: the two causal ones as the daemon gets
them (the per-frame way with its offset fusion, `fidex serve --smooth off`; the smoother with
guided detection), the batch as `fidex smooth` does (its causal pass, then one solve over the
recording, fidex_graph.solve.smoothing). A long run of projected corners times the smoother's update
over 10 000 frames.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.graph.crlb import corner_crlb
from fidex_graph.solve.estimator import FAILED, OK
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.model.robots import Robot
from fidex_graph.solve.smoothing import EpisodeSmoother
from fidex_graph.synthetic.scenes import Scene, sample_scene
from fidex_graph.synthetic.recording import corner_recording
from fidex_graph.solve.tracker import FixedLagTracker, TrackedFrame
from fidex_graph.synthetic.trajectories import waypoint_trajectory
from fidex_graph.model.transforms import axis_angle_to_matrix, invert, make_transform, rotation_angle
from fidex.service.frame_sources import Frame
from fidex.service.sim.recorder import COMMAND_RATE_HZ, RecordingEvents, record
from fidex.service.sim.world import sample_world
from fidex.service.state_estimators import FixedLagEstimator, PerFrameEstimator
from fidex.tools.bench.metrics import end_effector_error

CAUSAL_METHODS = ("per_frame", "fixed_lag")
METHODS = (*CAUSAL_METHODS, "batch")
RATE_HZ = 30.0
OBSERVABLE_BOUND_DEG = 1.0  # as in the state-estimation table
CORNER_NOISE_PX = 0.25  # for the bound: the debiased corner noise measured on these renders (docs/detector.md)
OFFSETS_AFTER_FRAMES = 300  # the offsets are scored after this much motion, and at the end
BUMP_DEG, BUMP_MM = 1.0, 5.0  # the camera's bump: a turn about a random axis and a shift in a random direction
WRONG_CAMERA_MM = 5.0  # a frame that says ok with its camera further off than this is counted


@dataclass(frozen=True)
class TrackingSize:
    recordings: int
    seconds: float
    long_run_frames: int

    @classmethod
    def quick(cls) -> "TrackingSize":
        return cls(recordings=1, seconds=12.0, long_run_frames=2000)

    @classmethod
    def full(cls) -> "TrackingSize":
        return cls(recordings=2, seconds=24.0, long_run_frames=10_000)


@dataclass
class _Scores:
    """One method's numbers over every frame of every recording."""

    errors: list[np.ndarray] = field(default_factory=list)  # (n,) rad per frame, nan when failed
    sigmas: list[np.ndarray] = field(default_factory=list)
    observable: list[np.ndarray] = field(default_factory=list)  # (n,) bool: bound under OBSERVABLE_BOUND_DEG
    ee_mm: list[float] = field(default_factory=list)
    camera_mm: list[float] = field(default_factory=list)
    camera_deg: list[float] = field(default_factory=list)
    base_covered: list[bool] = field(default_factory=list)
    predicted: list[bool] = field(default_factory=list)
    ok_but_camera_off: int = 0
    ms: list[float] = field(default_factory=list)  # per frame; the batch: per recording, its solve's ms per frame
    guided: list[int] = field(default_factory=list)
    offset_errors: dict[str, list[np.ndarray]] = field(default_factory=lambda: {"after": [], "final": []})
    play_errors: list[np.ndarray] = field(default_factory=list)
    reacquired_frames: list[int | None] = field(default_factory=list)  # per recording: frames after the bump until
    # the camera is within 1 mm again (None: never)


@dataclass(frozen=True)
class _Truth:
    """What scoring needs of a recorded frame once its image is gone."""

    index: int
    true_angles: np.ndarray
    true_base_T_camera: np.ndarray
    covered: tuple[str, ...]
    observable: np.ndarray  # (n,) bool


def tracking(robot: Robot, seed: int, size: TrackingSize, progress) -> dict:
    scores = {name: _Scores() for name in METHODS}
    for r in range(size.recordings):
        _run_recording(robot, np.random.default_rng([seed, 7, r]), size.seconds, scores,
                       lambda done, total: progress(f"tracking recording {r + 1}", done, total))
    rows = [_row(name, scores[name]) for name in METHODS]
    return {"rows": rows, "long_run": long_run(robot, seed, size.long_run_frames, progress),
            "recordings": size.recordings, "frames": len(scores["fixed_lag"].errors)}


def simulated_recording(robot: Robot, rng: np.random.Generator, seconds: float):
    """A world, the trajectory it follows and the events of one benchmark recording."""
    world = sample_world(robot, rng)
    scene = Scene(world.link_angles(), world.base_T_camera, world.camera)
    trajectory = waypoint_trajectory(robot, rng, seconds, COMMAND_RATE_HZ, start=world.link_angles(), seen_by=scene)
    axis = rng.normal(size=3)
    direction = rng.normal(size=3)
    bump = make_transform(axis_angle_to_matrix(axis / np.linalg.norm(axis), np.radians(BUMP_DEG)),
                          BUMP_MM * 1e-3 * direction / np.linalg.norm(direction))
    link_board = _best_seen_link_board(robot, world)
    events = RecordingEvents(covered={"base": (0.25 * seconds, 0.4 * seconds),
                                      link_board: (0.5 * seconds, 0.62 * seconds)},
                             bump=(0.8 * seconds, bump))
    return world, trajectory, events


def _best_seen_link_board(robot: Robot, world) -> str:
    seen = FramePipeline(robot, world.camera, EstimatorConfig.for_robot(robot)).observe(world.render()).observations
    links = [o for o in seen if o.board.link != robot.model.root]
    return max(links, key=lambda o: len(o.marker_ids)).board.name if links else robot.spec.boards[-1].name


def _run_recording(robot: Robot, rng: np.random.Generator, seconds: float, scores: dict, progress) -> None:
    world, trajectory, events = simulated_recording(robot, rng, seconds)
    config = EstimatorConfig.for_robot(robot)
    names = robot.model.joint_names
    with world:
        camera = world.camera
        estimators = {"per_frame": PerFrameEstimator(robot, camera, config, TrackerConfig(), 0.01, "contour"),
                      "fixed_lag": FixedLagEstimator(robot, camera, config, TrackerConfig(), "contour")}
        smoother = EpisodeSmoother(robot, camera, (camera.width, camera.height), config=config)
        observer = FramePipeline(robot, camera, config)  # the same detector as the smoother's first pass
        true_offsets, true_play = world.faults.offsets_rad, world.faults.backlash_rad
        total = int(trajectory.stamps[-1] * RATE_HZ) + 1
        bump_index = int(np.ceil(events.bump[0] * RATE_HZ))
        reacquired = dict.fromkeys(estimators)  # frames after the bump until the camera is within 1 mm
        truths = []
        for frame in record(world, trajectory, RATE_HZ, events):
            seen = observer.observe(frame.image)
            found = seen.observations
            bound = corner_crlb(robot.model, found, camera.camera_matrix, frame.true_angles,
                                frame.true_base_T_camera, CORNER_NOISE_PX).joint_sigmas if found else None
            observable = bound < np.radians(OBSERVABLE_BOUND_DEG) if bound is not None else np.zeros(len(names), bool)
            truth = _Truth(frame.index, frame.true_angles, frame.true_base_T_camera, frame.covered, observable)
            truths.append(truth)
            for name, estimator in estimators.items():
                result, _ = estimator.process(Frame(frame.image, frame.stamp), frame.readings)
                scores[name].ms.append(result.estimate.estimate_ms)
                camera_mm = _score_frame(robot, scores[name], result.estimate, result.guided_markers, truth)
                if frame.index >= bump_index and reacquired[name] is None and camera_mm < 1.0:
                    reacquired[name] = frame.index - bump_index
            smoother.add(frame.image, frame.stamp, np.array([frame.readings[n] for n in names]), seen)
            if frame.index + 1 == OFFSETS_AFTER_FRAMES:
                for name, estimator in estimators.items():
                    _score_calibration(robot, scores[name], _calibration_arrays(robot, estimator.calibration()),
                                       true_offsets, true_play, "after")
                early = smoother.finish().calibration  # the batch over the frames so far; the smoother goes on
                _score_calibration(robot, scores["batch"], _batch_arrays(early), true_offsets, true_play, "after")
            progress(frame.index + 1, total)
        for name, estimator in estimators.items():
            _score_calibration(robot, scores[name], _calibration_arrays(robot, estimator.calibration()),
                               true_offsets, true_play, "final")
            scores[name].reacquired_frames.append(reacquired[name])
        started = time.perf_counter()
        episode = smoother.finish()
        solve_ms = (time.perf_counter() - started) * 1e3
    _score_batch(robot, scores["batch"], episode, solve_ms, truths, bump_index)
    _score_calibration(robot, scores["batch"], _batch_arrays(episode.calibration), true_offsets, true_play, "final")


def _score_batch(robot: Robot, scores: _Scores, episode, solve_ms: float, truths: list[_Truth],
                 bump_index: int) -> None:
    """The batch's frames, scored as the causal methods' are; its time is the solve's over its frames
    (the causal pass it starts from costs what the fixed_lag row's update does)."""
    reacquired = None
    scores.ms.append(solve_ms / len(truths))
    for estimate, causal, truth in zip(episode.estimates, episode.results, truths):
        camera_mm = _score_frame(robot, scores, estimate, causal.guided_markers, truth)
        if truth.index >= bump_index and reacquired is None and camera_mm < 1.0:
            reacquired = truth.index - bump_index
    scores.reacquired_frames.append(reacquired)


def _score_frame(robot: Robot, scores: _Scores, estimate, guided_markers: int, truth: _Truth) -> float:
    """Add one frame's numbers; its camera error (mm, nan when failed)."""
    names = robot.model.joint_names
    scores.guided.append(guided_markers)
    scores.observable.append(truth.observable)
    scores.base_covered.append("base" in truth.covered)
    scores.predicted.append(estimate.predicted)
    if estimate.status == FAILED:
        scores.errors.append(np.full(len(names), np.nan))
        scores.sigmas.append(np.full(len(names), np.nan))
        for series in (scores.ee_mm, scores.camera_mm, scores.camera_deg):
            series.append(np.nan)
        return np.nan
    angles = np.array([estimate.joints[n] for n in names])
    scores.errors.append(angles - truth.true_angles)
    scores.sigmas.append(np.array([estimate.joint_sigmas[n] for n in names]))
    scores.ee_mm.append(end_effector_error(robot, truth.true_angles, angles)[0])
    difference = invert(truth.true_base_T_camera) @ estimate.base_T_camera
    camera_mm = float(np.linalg.norm(difference[:3, 3]) * 1e3)
    scores.camera_mm.append(camera_mm)
    scores.camera_deg.append(float(np.degrees(rotation_angle(difference[:3, :3]))))
    if estimate.status == OK and camera_mm > WRONG_CAMERA_MM:
        scores.ok_but_camera_off += 1
    return camera_mm


def _calibration_arrays(robot: Robot, calibration) -> tuple[np.ndarray, np.ndarray | None] | None:
    """A daemon estimator's calibration as (offsets, play) in joint order (play None when it has none)."""
    if calibration is None:
        return None
    names = robot.model.joint_names
    offsets = np.array([calibration.offsets[n] for n in names])
    return offsets, None if calibration.play is None else np.array([calibration.play[n] for n in names])


def _batch_arrays(calibration) -> tuple[np.ndarray, np.ndarray] | None:
    return None if calibration is None else (calibration.offsets, calibration.play)


def _score_calibration(robot: Robot, scores: _Scores, calibration, true_offsets, true_play, when: str) -> None:
    if calibration is None:
        scores.offset_errors[when].append(np.full(len(robot.model.joint_names), np.nan))
        return
    offsets, play = calibration
    scores.offset_errors[when].append(offsets - true_offsets)
    if when == "final" and play is not None:
        scores.play_errors.append(play - true_play)


def _row(name: str, s: _Scores) -> dict:
    errors, sigmas, observable = np.array(s.errors), np.array(s.sigmas), np.array(s.observable)
    answered = np.all(np.isfinite(errors), axis=1)
    seen = np.abs(errors[answered][observable[answered]])
    covered = np.array(s.base_covered) & answered
    camera_mm, camera_deg = np.array(s.camera_mm), np.array(s.camera_deg)
    z = np.abs(errors[answered] / sigmas[answered])
    arm = slice(0, errors.shape[1])
    return {
        "method": name,
        "joint_median_deg": _deg(np.median(seen)) if seen.size else None,
        "joint_p90_deg": _deg(np.percentile(seen, 90)) if seen.size else None,
        "ee_median_mm": _median(s.ee_mm),
        "camera_base_covered_mm": _median(camera_mm[covered]),
        "camera_base_covered_max_mm": float(np.max(camera_mm[covered])) if covered.any() else None,
        "camera_base_covered_deg": _median(camera_deg[covered]),
        "answered": float(np.mean(answered)),
        "answered_base_covered": float(np.mean(answered[np.array(s.base_covered)])) if any(s.base_covered) else None,
        "within_3_sigma": float(np.mean(z[:, arm] < 3)) if z.size else None,
        "within_3_sigma_predicted": float(np.mean(z[np.array(s.predicted)[answered]] < 3))
        if any(s.predicted) else None,
        "predicted_frames": int(sum(s.predicted)),
        "offset_error_after_deg": _offset_summary(s.offset_errors["after"]),
        "offset_error_final_deg": _offset_summary(s.offset_errors["final"]),
        "offset_errors_final_deg": [_deg_list(e) for e in s.offset_errors["final"]],
        "play_error_deg": _offset_summary(s.play_errors) if s.play_errors else None,
        "play_errors_deg": [_deg_list(e) for e in s.play_errors],
        "update_ms_median": _median(s.ms),
        "update_ms_p99": float(np.percentile(s.ms, 99)) if s.ms and name in CAUSAL_METHODS else None,
        "guided_markers_per_frame": float(np.mean(s.guided)) if s.guided else None,
        "bump_reacquired_frames": list(s.reacquired_frames),
        "ok_with_camera_over_5mm": s.ok_but_camera_off,
        "frames": len(s.errors),
    }


def _offset_summary(errors: list[np.ndarray]) -> float | None:
    """Median over recordings and the arm's joints of |offset error| (deg); the jaw's offset (half-turn
    homing, seen only when its board shows) is reported per joint but kept out of the summary."""
    values = np.abs(np.array(errors)[:, :-1]) if errors else np.zeros(0)
    values = values[np.isfinite(values)]
    return _deg(np.median(values)) if values.size else None


def _deg(value: float) -> float:
    return float(np.degrees(value))


def _deg_list(values: np.ndarray) -> list[float | None]:
    return [None if not np.isfinite(v) else round(float(np.degrees(v)), 4) for v in values]


def _median(values) -> float | None:
    values = np.asarray(values, float)
    values = values[np.isfinite(values)]
    return float(np.median(values)) if values.size else None


def long_run(robot: Robot, seed: int, frames: int, progress) -> dict:
    """The smoother's update time (wall and CPU) over `frames` frames of projected corners with noise."""
    rng = np.random.default_rng([seed, 8])
    scene = sample_scene(robot, rng)
    trajectory = waypoint_trajectory(robot, rng, frames / RATE_HZ, RATE_HZ, seen_by=scene)
    recording = corner_recording(robot, trajectory, scene, rng, noise_px=CORNER_NOISE_PX,
                                 offsets=np.radians(rng.normal(0, 2, len(robot.model.joints))),
                                 play=np.radians(rng.uniform(0.5, 1.0, len(robot.model.joints))))
    camera = scene.camera
    tracker = FixedLagTracker(robot.model, camera, (camera.width, camera.height),
                              EstimatorConfig.for_robot(robot, marker_corner_sigma_px=0.5))
    wall, cpu = [], []
    for k, frame in enumerate(recording.frames):
        started, started_cpu = time.perf_counter(), time.process_time()
        tracker.update(TrackedFrame(frame.stamp, frame.observations, frame.readings))
        wall.append((time.perf_counter() - started) * 1e3)
        cpu.append((time.process_time() - started_cpu) * 1e3)
        if (k + 1) % 500 == 0 or k + 1 == frames:
            progress("tracking long run", k + 1, frames)
    head, tail = slice(0, min(1000, frames)), slice(max(0, frames - 1000), frames)
    return {"frames": frames,
            "first_1000_median_ms": float(np.median(wall[head])), "last_1000_median_ms": float(np.median(wall[tail])),
            "first_1000_median_cpu_ms": float(np.median(cpu[head])), "last_1000_median_cpu_ms": float(np.median(cpu[tail])),
            "median_ms": float(np.median(wall)), "p99_ms": float(np.percentile(wall, 99)),
            "median_cpu_ms": float(np.median(cpu)), "p99_cpu_ms": float(np.percentile(cpu, 99))}

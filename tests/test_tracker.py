"""The fixed-lag tracker against synthetic corner-level recordings with known truth."""

import gtsam
import numpy as np
import pytest
from scipy import stats

from fidex_graph.vision.board_observation import group_by_board
from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.vision.detection import MarkerDetection
from fidex_graph.solve.estimator import DEGRADED, FAILED, OK
from fidex_graph.synthetic.scenes import TICKS_PER_TURN, Scene, project_corners, sample_scene
from fidex_graph.synthetic.recording import CornerRecording, RecordedFrame, corner_recording, play_sides
from fidex_graph.solve.policy import PREDICTED_REASON
from fidex_graph.solve.tracker import BUMP_REASON, NUMERIC_RESTART_REASON, FixedLagTracker, TrackedFrame
from fidex_graph.synthetic.trajectories import Trajectory, waypoint_trajectory
from fidex_graph.model.transforms import invert, make_transform, rotation_angle, axis_angle_to_matrix

SIZE = (1280, 720)


def recording(robot, seed, seconds, *, offsets=None, play=None, **kwargs):
    rng = np.random.default_rng(seed)
    scene = sample_scene(robot, rng)
    trajectory = waypoint_trajectory(robot, rng, seconds, 30, seen_by=scene)
    offsets = np.radians(rng.normal(0, 2, 6)) if offsets is None else offsets
    play = np.radians(rng.uniform(0.5, 1.0, 6)) if play is None else play
    return scene, corner_recording(robot, trajectory, scene, rng, offsets=offsets, play=play, **kwargs)


def track(robot, rec, noise_px=0.5, readings=True, intrinsics=True, **tracking):
    tracker = FixedLagTracker(robot.model, rec.camera if intrinsics else None, SIZE,
                              EstimatorConfig(marker_corner_sigma_px=noise_px), TrackerConfig(**tracking))
    return [tracker.update(TrackedFrame(f.stamp, f.observations, f.readings if readings else None))
            for f in rec.frames]


def errors(robot, estimates, rec):
    names = robot.model.joint_names
    return np.array([[e.joints[n] for n in names] for e in estimates]) - np.array([f.true_angles for f in rec.frames])


def sigmas(robot, estimates):
    return np.array([[e.joint_sigmas[n] for n in robot.model.joint_names] for e in estimates])


def camera_error_m(estimate, frame) -> float:
    return float(np.linalg.norm(estimate.base_T_camera[:3, 3] - frame.true_base_T_camera[:3, 3]))


def in_full_view(robot, seed):
    """A scene in which every board shows."""
    for attempt in range(500):
        rng = np.random.default_rng([seed, attempt])
        scene = sample_scene(robot, rng)
        still = Trajectory(np.zeros(1), scene.angles[None], np.zeros((1, len(scene.angles))))
        if {o.board.link for o in corner_recording(robot, still, scene, rng).frames[0].observations} \
                == set(robot.model.links):
            return scene, rng
    raise AssertionError("no such scene")


def sway(robot, seed, seconds, amplitude_rad=0.1, frequency_hz=0.5):
    """The arm swaying gently about a pose where every board shows, so that every board stays in
    view and every joint reverses (its play changes sides)."""
    scene, rng = in_full_view(robot, seed)
    stamps = np.arange(int(seconds * 30)) / 30
    phase = rng.uniform(0, 2 * np.pi, 6)
    argument = 2 * np.pi * frequency_hz * stamps[:, None] + phase
    return scene, Trajectory(stamps, scene.angles + amplitude_rad * np.sin(argument),
                             amplitude_rad * 2 * np.pi * frequency_hz * np.cos(argument))


def ramp(robot, seed, seconds, speed_rad_s=0.03):
    """Every joint turning at its own constant speed from a pose where every board shows."""
    scene, rng = in_full_view(robot, seed)
    stamps = np.arange(int(seconds * 30)) / 30
    velocity = speed_rad_s * rng.choice([-1.0, 1.0], 6)
    return scene, Trajectory(stamps, scene.angles + stamps[:, None] * velocity, np.tile(velocity, (len(stamps), 1)))


def noise_free(robot, scene, trajectory):
    # The calibration at its priors' means, so that the priors agree with the truth and bias nothing.
    return corner_recording(robot, trajectory, scene, np.random.default_rng(0), quantise=False,
                            offsets=np.zeros(6), play=np.full(6, TrackerConfig.play_prior_rad))


@pytest.mark.parametrize("motion_model, trajectory", [("random_walk", "still"), ("constant_velocity", "ramp")])
def test_noise_free_recording_is_recovered_exactly(so100, motion_model, trajectory):
    """Where the motion model holds exactly (an arm at rest for the random walk, constant speeds for
    constant velocity) noise-free corners and readings give back the truth. The first frames start
    from a prediction that does not know the speed yet: variables that moved less than the
    relinearisation threshold (1e-3) keep a first-order error there."""
    scene, moving = ramp(so100, 4, 3.0, speed_rad_s=0.0 if trajectory == "still" else 0.03)
    rec = noise_free(so100, scene, moving)
    estimates = track(so100, rec, motion_model=motion_model)
    assert all({o.board.link for o in f.observations} == set(so100.model.links) for f in rec.frames)
    error = np.abs(errors(so100, estimates, rec)).max(axis=1)
    assert error[:3].max() < 1e-5 and error[3:].max() < 1e-6
    assert max(camera_error_m(e, f) for e, f in zip(estimates, rec.frames)) < 1e-6


@pytest.mark.parametrize("motion_model", ["random_walk", "constant_velocity"])
def test_noise_free_reversals_give_offsets_and_play(so100, motion_model):
    """A swaying arm's joints change sides of their play: offsets and play come out separately."""
    scene, moving = sway(so100, 4, 3.0)
    rec = noise_free(so100, scene, moving)
    final = track(so100, rec, motion_model=motion_model)[-1]
    names = so100.model.joint_names
    np.testing.assert_allclose([final.offsets[n] for n in names], rec.offsets, atol=1e-5)
    np.testing.assert_allclose([final.play[n] for n in names], rec.play, atol=1e-5)


def test_errors_agree_with_reported_sigmas(so100):
    """Normalised joint errors over several noisy recordings look like unit Gaussians or narrower."""
    z = []
    for seed in range(5):
        _, rec = recording(so100, 10 + seed, 2.0, noise_px=0.3)
        estimates = track(so100, rec, noise_px=0.3)
        assert all(e.status != FAILED for e in estimates)
        z.append((errors(so100, estimates, rec) / sigmas(so100, estimates))[:, :5].ravel())
    z = np.concatenate(z)
    assert np.mean(np.abs(z) < 3) > 0.95
    assert 0.4 < np.sqrt(np.mean(z**2)) < 1.4


def test_tracking_beats_frames_alone_and_learns_the_play(so100):
    from fidex_graph.solve.estimator import estimate_frame
    _, rec = recording(so100, 21, 8.0, noise_px=0.3)
    estimates = track(so100, rec, noise_px=0.3)
    config = EstimatorConfig(marker_corner_sigma_px=0.3)
    lone = [estimate_frame(so100.model, f.observations, rec.camera, SIZE, f.readings, config) for f in rec.frames]
    tracked = np.median(np.abs(errors(so100, estimates, rec))[:, :5])
    alone = np.median(np.abs(errors(so100, lone, rec))[:, :5])
    assert tracked < 0.7 * alone
    assert all(camera_error_m(e, f) < 1e-3 for e, f in zip(estimates[30:], rec.frames[30:]))


def test_frames_without_boards_are_predicted_with_growing_sigmas(so100):
    everything = tuple(board.name for board in so100.spec.boards)
    _, rec = recording(so100, 31, 3.0, noise_px=0.3, hidden={name: (1.5, 2.2) for name in everything})
    estimates = track(so100, rec, noise_px=0.3)
    hidden = [i for i, f in enumerate(rec.frames) if 1.5 <= f.stamp < 2.2]
    assert all(estimates[i].predicted and estimates[i].status == DEGRADED and
               estimates[i].reasons[0] == PREDICTED_REASON for i in hidden)
    assert not any(estimates[i].predicted for i in range(len(rec.frames)) if i not in hidden)
    # With the readings and the learnt calibration the joints stay within their sigmas.
    z = (errors(so100, estimates, rec) / sigmas(so100, estimates))[hidden, :5]
    assert np.mean(np.abs(z) < 3) > 0.9
    # The camera does not move: it is carried through.
    assert all(camera_error_m(estimates[i], rec.frames[i]) < 2e-3 for i in hidden)


def test_predicted_sigmas_grow_without_readings(so100):
    everything = tuple(board.name for board in so100.spec.boards)
    _, rec = recording(so100, 32, 2.5, noise_px=0.3, readings=False, hidden={name: (1.5, 2.0) for name in everything})
    estimates = track(so100, rec, noise_px=0.3, readings=False)
    hidden = [i for i, f in enumerate(rec.frames) if 1.5 <= f.stamp < 2.0]
    growth = sigmas(so100, [estimates[i] for i in hidden])[:, :5]
    assert np.all(np.diff(growth, axis=0) > 0)
    z = (errors(so100, estimates, rec) / sigmas(so100, estimates))[hidden, :5]
    assert np.mean(np.abs(z) < 3) > 0.9


def test_base_board_covered_keeps_the_camera(so100):
    _, rec = recording(so100, 41, 4.0, noise_px=0.3, hidden={"base": (1.0, 4.0)})
    estimates = track(so100, rec, noise_px=0.3)
    covered = [i for i, f in enumerate(rec.frames) if f.stamp >= 1.0]
    assert all(estimates[i].status != FAILED for i in covered)
    assert max(camera_error_m(estimates[i], rec.frames[i]) for i in covered) < 2e-3
    rotation = max(rotation_angle(invert(estimates[i].base_T_camera)[:3, :3] @ rec.frames[i].true_base_T_camera[:3, :3])
                   for i in covered)
    assert np.degrees(rotation) < 0.1


def test_a_bumped_camera_is_found_and_re_estimated(so100):
    bump = make_transform(axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), np.radians(1.0)), np.array([0.006, -0.004, 0.0]))
    _, rec = recording(so100, 51, 4.0, noise_px=0.3, bump=(2.0, bump))
    estimates = track(so100, rec, noise_px=0.3)
    first = next(i for i, f in enumerate(rec.frames) if f.stamp >= 2.0)
    flagged = [i for i in range(first, first + 3) if BUMP_REASON in estimates[i].reasons]
    assert flagged, "the bump is said within 3 frames"
    assert camera_error_m(estimates[first + 3], rec.frames[first + 3]) < 1e-3
    assert not [i for i, (e, f) in enumerate(zip(estimates, rec.frames))
                if e.status == OK and camera_error_m(e, f) > 5e-3]


def test_a_wrong_detection_is_rejected(so100):
    _, clean = recording(so100, 61, 2.0, noise_px=0.3)
    _, spoilt = recording(so100, 61, 2.0, noise_px=0.3)
    board = max(spoilt.frames[30].observations, key=lambda o: len(o.marker_ids))
    board.pixels[0] += 25.0  # one marker 25 px off: a wrong detection
    reference, estimates = track(so100, clean, noise_px=0.3), track(so100, spoilt, noise_px=0.3)
    assert board.marker_ids[0] in estimates[30].rejected_markers
    # Neither that frame nor the window after it moves by more than a fraction of its sigma.
    shift = np.abs(errors(so100, estimates, spoilt) - errors(so100, reference, clean))[30:]
    assert np.all(shift < 0.2 * sigmas(so100, reference)[30:])


def test_a_long_gap_re_initialises(so100):
    rng = np.random.default_rng(71)
    scene = sample_scene(so100, rng)
    first, second = (corner_recording(so100, waypoint_trajectory(so100, rng, 1.0, 30, seen_by=scene), scene, rng,
                                      noise_px=0.3) for _ in range(2))  # the arm elsewhere after the gap
    tracker = FixedLagTracker(so100.model, first.camera, SIZE, EstimatorConfig(marker_corner_sigma_px=0.3))
    for f in first.frames:
        tracker.update(TrackedFrame(f.stamp, f.observations, f.readings))
    frame = second.frames[0]
    estimate = tracker.update(TrackedFrame(frame.stamp + 6.0, frame.observations, frame.readings))
    names = so100.model.joint_names
    error = np.array([estimate.joints[n] for n in names]) - frame.true_angles
    assert np.abs(error[:5]).max() < np.radians(0.5)


def test_the_window_stays_bounded(so100):
    """5000 frames of an arm at rest: the smoother's variables and live factors stop growing."""
    _, rec = recording(so100, 81, 1 / 30, noise_px=0.3)
    frame = rec.frames[0]
    tracker = FixedLagTracker(so100.model, rec.camera, SIZE, EstimatorConfig(marker_corner_sigma_px=0.3))
    sizes = []
    for t in range(5000):
        tracker.update(TrackedFrame(t / 30, frame.observations, frame.readings))
        if t % 500 == 499:
            isam = tracker._window.isam
            graph = isam.getFactorsUnsafe()
            live = sum(1 for i in range(graph.size()) if graph.exists(i))
            sizes.append((isam.size(), live))
    assert sizes[-1][0] <= sizes[1][0] and sizes[-1][1] <= sizes[1][1] + 5, sizes


def test_frames_further_apart_than_the_lag_and_repeated_track_across_camera_segments(so100):
    """A loaded daemon may see a frame every 0.3-0.7 s (longer than the lag, a new camera segment
    every few frames) and the same stamp twice: both once made the window's system indeterminate."""
    _, rec = recording(so100, 81, 12.0, noise_px=0.3)
    gaps = np.random.default_rng(81).uniform(0.3, 0.7, 20)
    picked, stamp = [], 0.0
    for gap in gaps:
        stamp += gap
        picked.append(min(range(len(rec.frames)), key=lambda k: abs(rec.frames[k].stamp - stamp)))
    picked += [picked[-1]] * 3
    tracker = FixedLagTracker(so100.model, rec.camera, SIZE, EstimatorConfig(marker_corner_sigma_px=0.3))
    for k in picked:
        f = rec.frames[k]
        estimate = tracker.update(TrackedFrame(f.stamp, f.observations, f.readings))
        assert estimate.status != FAILED and camera_error_m(estimate, f) < 2e-3, (k, estimate.reasons)
        assert NUMERIC_RESTART_REASON not in estimate.reasons  # tracked, not restarted


def test_an_indeterminate_window_restarts_the_track_instead_of_raising(so100, monkeypatch):
    from fidex_graph.graph import window_smoother

    _, rec = recording(so100, 91, 1.0, noise_px=0.3)
    tracker = FixedLagTracker(so100.model, rec.camera, SIZE, EstimatorConfig(marker_corner_sigma_px=0.3))
    for f in rec.frames[:10]:
        tracker.update(TrackedFrame(f.stamp, f.observations, f.readings))
    real = window_smoother.WindowSmoother.update

    def fails_once(self, *args, **kwargs):
        monkeypatch.setattr(window_smoother.WindowSmoother, "update", real)
        raise RuntimeError("Indeterminate linear system detected while working near variable c0")

    monkeypatch.setattr(window_smoother.WindowSmoother, "update", fails_once)
    f = rec.frames[10]
    estimate = tracker.update(TrackedFrame(f.stamp, f.observations, f.readings))
    assert NUMERIC_RESTART_REASON in estimate.reasons and estimate.status != FAILED
    for f in rec.frames[11:]:
        estimate = tracker.update(TrackedFrame(f.stamp, f.observations, f.readings))
    assert camera_error_m(estimate, rec.frames[-1]) < 2e-3
    assert NUMERIC_RESTART_REASON not in estimate.reasons


def orbiting_camera(robot, seed, seconds, noise_px=0.3):
    """The swaying arm (every board in view) seen by a camera that moves along a known path: a
    0.5 Hz oscillation of 4 cm along one random axis and 3 deg about another, at up to 0.13 m/s
    and 0.05 rad/s. Corners and readings as corner_recording makes them, each frame from its own
    camera pose."""
    scene, trajectory = sway(robot, seed, seconds)
    rng = np.random.default_rng([seed, 1])
    along, about = (axis / np.linalg.norm(axis) for axis in rng.normal(size=(2, 3)))
    offsets, play = np.radians(rng.normal(0, 2, 6)), np.radians(rng.uniform(0.5, 1.0, 6))
    tick = 2 * np.pi / TICKS_PER_TURN
    frames = []
    for stamp, angles, side in zip(trajectory.stamps, trajectory.angles, play_sides(trajectory.velocities)):
        phase = np.sin(2 * np.pi * 0.5 * stamp)
        base_T_camera = scene.base_T_camera @ make_transform(axis_angle_to_matrix(about, np.radians(3.0) * phase),
                                                             0.04 * phase * along)
        seen = Scene(angles, base_T_camera, scene.camera)
        detections = [MarkerDetection(i, c + rng.normal(scale=noise_px, size=c.shape))
                      for i, c in project_corners(robot, seen).items()]
        readings = np.round((angles + play * side) / tick) * tick - offsets
        frames.append(RecordedFrame(float(stamp), group_by_board(robot.spec, detections, scene.camera),
                                    dict(zip(robot.model.joint_names, readings.tolist())), angles.copy(),
                                    base_T_camera, side.copy()))
    return CornerRecording(scene.camera, frames, offsets, play)


def camera_mahalanobis2(estimates, rec) -> np.ndarray:
    """Per frame, the squared Mahalanobis distance of the true camera pose from the estimate under its
    reported covariance (gtsam's tangent at the estimate: truth = estimate * Exp(delta)); chi2(6)
    when the sigmas are right."""
    d2 = []
    for estimate, frame in zip(estimates, rec.frames):
        delta = gtsam.Pose3.Logmap(gtsam.Pose3(estimate.base_T_camera).between(gtsam.Pose3(frame.true_base_T_camera)))
        d2.append(delta @ np.linalg.solve(estimate.camera_covariance, delta))
    return np.array(d2)


def assert_camera_within_its_sigmas(estimates, rec, independent_frames: int | None):
    """Each frame's d2 is chi2(6) when the sigmas are right: at most 5 % of the frames beyond its
    99.9 % point (0.1 % expected). Consecutive frames' errors are correlated; where the camera is a
    variable per frame, taken to hold at least `independent_frames` frames' worth of independent
    errors, the mean d2 / 6 lies within chi2(6 k) / (6 k)'s 99.9 % interval (sigmas neither under-
    nor overstated). A static camera is one variable: its d2 is one draw, so no mean is checked."""
    d2 = camera_mahalanobis2(estimates, rec)
    assert np.mean(d2 < stats.chi2.ppf(0.999, 6)) >= 0.95, np.round(d2, 1)
    if independent_frames is not None:
        dof = 6 * independent_frames
        low, high = stats.chi2.ppf([0.0005, 0.9995], dof) / dof
        assert low < np.mean(d2) / 6 < high, (np.mean(d2) / 6, low, high)


def test_a_moving_camera_is_followed_within_its_sigmas(so100):
    """camera_motion="moving": one camera pose per frame. The camera sweeps 8 cm and 6 deg, far more
    than its sigmas (sub-millimetre), so a camera that did not follow would be hundreds of sigmas off."""
    rec = orbiting_camera(so100, 4, 3.0)
    assert all({o.board.link for o in f.observations} == set(so100.model.links) for f in rec.frames)
    estimates = track(so100, rec, noise_px=0.3, camera_motion="moving")
    assert all(e.status == OK for e in estimates), {r for e in estimates for r in e.reasons}
    # Each frame's pose rests mostly on its own corners (0.4 mm against the speed's 17 mm per frame).
    assert_camera_within_its_sigmas(estimates, rec, independent_frames=len(rec.frames) // 10)
    z = (errors(so100, estimates, rec) / sigmas(so100, estimates))[:, :5]
    assert np.mean(np.abs(z) < 3) > 0.95 and 0.4 < np.sqrt(np.mean(z**2)) < 1.4


def test_an_unknown_focal_length_is_estimated_within_its_sigma(so100):
    """No intrinsics: the focal length is one more shared variable (principal point at the centre,
    which the synthetic pinhole camera has). Its estimate lies within 3 of its sigmas of the truth
    from the 10th frame on, and its sigma shrinks as frames add up."""
    scene, trajectory = sway(so100, 4, 3.0)
    rec = corner_recording(so100, trajectory, scene, np.random.default_rng(5), noise_px=0.3,
                           offsets=np.radians([1.0, -2.0, 0.5, 1.5, -1.0, 2.0]), play=np.full(6, np.radians(0.7)))
    estimates = track(so100, rec, noise_px=0.3, intrinsics=False)
    truth = rec.camera.camera_matrix[0, 0]
    focal = np.array([e.camera_matrix[0, 0] for e in estimates])
    focal_sigma = np.array([e.focal_sigma_px for e in estimates])
    assert all(e.status != FAILED and "intrinsics unknown: focal length estimated from the boards" in e.reasons
               for e in estimates)
    assert np.all(np.abs(focal - truth)[9:] < 3 * focal_sigma[9:]), (focal[9:] - truth) / focal_sigma[9:]
    assert focal_sigma[-1] < 0.5 * focal_sigma[0]
    assert_camera_within_its_sigmas(estimates, rec, independent_frames=None)


def test_a_restart_that_is_indeterminate_too_starts_from_the_frame_alone(so100, monkeypatch):
    """The update and the restart with the carried camera both fail (a carried camera the frame
    cannot pin): the track starts from the frame alone and goes on, never raising."""
    from fidex_graph.graph import window_smoother

    _, rec = recording(so100, 91, 1.0, noise_px=0.3)
    tracker = FixedLagTracker(so100.model, rec.camera, SIZE, EstimatorConfig(marker_corner_sigma_px=0.3))
    for f in rec.frames[:10]:
        tracker.update(TrackedFrame(f.stamp, f.observations, None))
    real, failures = window_smoother.WindowSmoother.update, []

    def fails_twice(self, *args, **kwargs):
        failures.append(1)
        if len(failures) == 2:
            monkeypatch.setattr(window_smoother.WindowSmoother, "update", real)
        raise RuntimeError("Indeterminate linear system detected while working near variable c19")

    monkeypatch.setattr(window_smoother.WindowSmoother, "update", fails_twice)
    f = rec.frames[10]
    estimate = tracker.update(TrackedFrame(f.stamp, f.observations, None))
    assert len(failures) == 2 and NUMERIC_RESTART_REASON in estimate.reasons and estimate.status != FAILED
    for f in rec.frames[11:]:
        estimate = tracker.update(TrackedFrame(f.stamp, f.observations, None))
    assert camera_error_m(estimate, rec.frames[-1]) < 2e-3

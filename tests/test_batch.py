"""The batch solve over a whole recording (fidex_graph.solve.batch), its linear-time marginals
(fidex_graph.graph.block_marginals) and the motor-map fit (fidex_graph.solve.motor_map), against ground truth
from synthetic recordings and against gtsam's own marginals."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fidex_graph.solve import batch, motor_map
from fidex_graph.graph import keys
from fidex_graph.graph.block_marginals import Layout, marginals
from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.solve.estimator import estimate_frame
from fidex_graph.solve.pipeline import ImageObservations
from fidex_graph.solve.smoothing import EpisodeSmoother, SmoothingOptions
from fidex_graph.synthetic.recording import corner_recording, play_sides
from fidex_graph.model.transforms import axis_angle_to_matrix, make_transform
from test_tracker import (SIZE, assert_camera_within_its_sigmas, errors, orbiting_camera, recording, sigmas, sway,
                          track)


@pytest.fixture
def rng():
    return np.random.default_rng(11)


def chain_graph(rng, frames: int):
    """A random chain: per frame two joint variables tied to the next frame, a shared camera pose and
    a shared offset measured through every frame."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    camera, offset = keys.camera_key(), keys.offset_key(0)
    values.insert(camera, gtsam.Pose3(gtsam.Rot3.Rodrigues(rng.normal(size=3) * 0.1), rng.normal(size=3)))
    values.insert(offset, np.array([0.1]))
    graph.add(gtsam.PriorFactorPose3(camera, values.atPose3(camera), gtsam.noiseModel.Isotropic.Sigma(6, 0.3)))
    graph.add(gtsam.PriorFactorVector(offset, np.zeros(1), gtsam.noiseModel.Isotropic.Sigma(1, 0.05)))
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.02)
    for t in range(frames):
        for j in range(2):
            key = keys.joint_key(j, t)
            values.insert(key, rng.normal(size=1))
            graph.add(gtsam.PriorFactorVector(key, values.atVector(key) + rng.normal(size=1) * 0.01, noise))
            if t:
                graph.add(gtsam.BetweenFactorVector(keys.joint_key(j, t - 1), key, rng.normal(size=1) * 0.01, noise))
        # a measurement of frame t through the shared variables: frame and arrow blocks coupled
        graph.add(gtsam.BetweenFactorVector(offset, keys.joint_key(0, t), np.zeros(1), noise))
    layout = Layout([[keys.joint_key(0, t), keys.joint_key(1, t)] for t in range(frames)], [camera, offset])
    return graph, values, layout


def test_block_marginals_are_gtsams(rng):
    graph, values, layout = chain_graph(rng, 40)
    ours = marginals(graph, values, layout)
    theirs = gtsam.Marginals(graph, values)
    for t in (0, 17, 39):
        pair = [keys.joint_key(0, t), keys.joint_key(1, t)]
        expected = theirs.jointMarginalCovariance(pair).fullMatrix()
        assert np.allclose(ours.of(*pair), expected, rtol=1e-7, atol=1e-14)
    assert np.allclose(ours.of(keys.camera_key()), theirs.marginalCovariance(keys.camera_key()), rtol=1e-7)
    assert np.allclose(ours.of(keys.offset_key(0)), theirs.marginalCovariance(keys.offset_key(0)), rtol=1e-7)


def test_block_marginals_refuse_a_factor_across_frames(rng):
    graph, values, layout = chain_graph(rng, 5)
    graph.add(gtsam.BetweenFactorVector(keys.joint_key(0, 0), keys.joint_key(0, 3), np.zeros(1),
                                        gtsam.noiseModel.Isotropic.Sigma(1, 1.0)))
    with pytest.raises(ValueError, match="neighbours"):
        marginals(graph, values, layout)


def test_the_motor_map_fit_finds_sign_and_offset_through_outliers(rng):
    frames = 200
    angles = np.stack([np.linspace(-1.0, 1.0, frames), np.linspace(0.2, 0.5, frames),
                       np.full(frames, 0.3)], axis=1)
    scale = np.array([np.pi / 180, -np.pi / 180, np.pi / 180])
    offset = np.array([0.05, -0.3, 0.0])
    readings = (angles - offset) / scale + rng.normal(size=angles.shape) * 0.1  # degrees with encoder noise
    sigmas = np.full(angles.shape, np.radians(0.2))
    angles_seen = angles.copy()
    angles_seen[::25, 0] += 0.3  # wrong detections
    maps = motor_map.fit(angles_seen, sigmas, readings)
    assert maps[0] is not None and maps[1] is not None
    for j in (0, 1):
        assert np.sign(maps[j].scale) == np.sign(scale[j])
        assert abs(maps[j].scale - scale[j]) < 0.005 * abs(scale[j])
        assert abs(maps[j].offset_rad - offset[j]) < np.radians(0.1)
    assert maps[2] is None, "a joint that never moved fixes no line"


@pytest.mark.parametrize("frames", [300, 100_000])
def test_the_motor_map_fits_offset_and_play_of_joints_seen_both_ways(rng, frames):
    """Readings in degrees lagging links that sway both ways by their play: scale, offset and play come
    back, also from a recording long enough that a frames-by-frames matrix would not fit in memory."""
    t = np.arange(frames) / 30
    angles = np.stack([0.5 * np.sin(2 * np.pi * 0.3 * t), 0.3 * np.sin(2 * np.pi * 0.2 * t + 1.0) - 0.5,
                       0.4 * np.cos(2 * np.pi * 0.25 * t)], axis=1)
    sides = play_sides(np.gradient(angles, axis=0))
    scale = np.array([np.pi / 180, -np.pi / 180, np.pi / 180])
    offset, play = np.array([0.05, -0.3, 0.02]), np.radians([0.3, 0.5, 0.2])
    readings = (angles - offset + play * sides) / scale + rng.normal(size=angles.shape) * 0.02
    maps = motor_map.fit(angles + rng.normal(size=angles.shape) * np.radians(0.05),
                         np.full(angles.shape, np.radians(0.05)), readings)
    for j in range(3):
        assert maps[j].units == motor_map.DEGREES and maps[j].scale == scale[j]
        assert abs(maps[j].offset_rad - offset[j]) < np.radians(0.02), np.degrees(maps[j].offset_rad - offset[j])
        assert abs(maps[j].play_rad - play[j]) < np.radians(0.02), np.degrees(maps[j].play_rad - play[j])


def test_a_motor_map_of_a_joint_seen_one_way_only_leaves_the_play_unknown(rng):
    angles = np.linspace(-0.5, 0.5, 200)[:, None] * np.ones(3)
    readings = np.degrees(angles - 0.1 + np.radians(0.4)) + rng.normal(size=angles.shape) * 0.02
    maps = motor_map.fit(angles, np.full(angles.shape, np.radians(0.05)), readings)
    assert all(m.play_rad is None for m in maps)
    # only offset - play * side is known: the line's intercept
    assert all(abs(m.offset_rad - (0.1 - np.radians(0.4))) < np.radians(0.02) for m in maps)


@pytest.fixture(scope="module")
def synthetic(so100):
    _, rec = recording(so100, 3, 6.0, noise_px=0.3)
    tracked = track(so100, rec, noise_px=0.3)
    return rec, tracked, batch_over(so100, rec, tracked)


def test_the_batch_halves_the_per_frame_error_beats_the_tracker_and_its_sigmas_hold(so100, synthetic):
    rec, tracked, solved = synthetic
    batch_errors, tracker_errors = errors(so100, solved.estimates, rec), errors(so100, tracked, rec)
    every = slice(None, None, 4)
    alone = [estimate_frame(so100.model, f.observations, rec.camera, SIZE, f.readings,
                            EstimatorConfig(marker_corner_sigma_px=0.3)) for f in rec.frames[every]]
    alone_errors = np.array([[e.joints[n] for n in so100.model.joint_names] for e in alone]) - \
        np.array([f.true_angles for f in rec.frames[every]])
    arm = slice(0, 5)  # this scene never shows the jaw's board: the gripper is the readings' alone
    assert np.median(np.abs(batch_errors[:, arm])) <= 0.5 * np.median(np.abs(alone_errors[:, arm]))
    assert np.median(np.abs(batch_errors[:, arm])) < np.median(np.abs(tracker_errors[:, arm]))
    assert np.mean(np.abs(batch_errors) <= 3 * sigmas(so100, solved.estimates)) >= 0.95


def test_the_batch_recovers_the_offsets_within_their_sigmas(so100, synthetic):
    rec, _, solved = synthetic
    error = solved.calibration.offsets - rec.offsets
    assert np.all(np.abs(error) <= 3 * solved.calibration.offset_sigmas + np.radians(0.02)), np.degrees(error)


def batch_over(robot, rec, tracked, intrinsics=True, **tracking):
    """The batch over `rec`, started from the tracker's pass as the smoother starts it."""
    config = EstimatorConfig(marker_corner_sigma_px=0.3)
    names = robot.model.joint_names
    frames = [batch.BatchFrame(f.stamp, f.observations, np.array([f.readings[n] for n in names]),
                               np.array([e.joints[n] for n in names]), e.base_T_camera, e.camera_covariance)
              for f, e in zip(rec.frames, tracked)]
    n = len(names)
    prior = batch.ReadingModel(np.zeros(n), np.array(config.offset_prior_sigma_rad),
                               np.full(n, TrackerConfig.play_prior_rad), np.full(n, TrackerConfig.play_prior_sigma_rad))
    return batch.solve(robot.model, frames, rec.camera if intrinsics else None, SIZE, prior, config,
                       TrackerConfig(**tracking))


def test_the_batch_follows_a_moving_camera_within_its_sigmas(so100):
    """camera_motion="moving" (test_tracker.orbiting_camera: 8 cm and 6 deg of camera travel): every
    frame's camera pose from the batch agrees with the truth under its covariance, one per frame."""
    rec = orbiting_camera(so100, 4, 3.0)
    tracked = track(so100, rec, noise_px=0.3, camera_motion="moving")
    solved = batch_over(so100, rec, tracked, camera_motion="moving")
    assert_camera_within_its_sigmas(solved.estimates, rec, independent_frames=len(rec.frames) // 10)
    z = (errors(so100, solved.estimates, rec) / sigmas(so100, solved.estimates))[:, :5]
    assert np.mean(np.abs(z) < 3) > 0.95 and 0.4 < np.sqrt(np.mean(z**2)) < 1.4


def test_the_batch_estimates_an_unknown_focal_length_within_its_sigma(so100):
    """No intrinsics: one focal length for the recording, within 3 sigmas of the truth, and no less
    sure than the causal tracker's last estimate (it holds every frame's information too)."""
    scene, trajectory = sway(so100, 4, 3.0)
    rec = corner_recording(so100, trajectory, scene, np.random.default_rng(5), noise_px=0.3,
                           offsets=np.radians([1.0, -2.0, 0.5, 1.5, -1.0, 2.0]), play=np.full(6, np.radians(0.7)))
    tracked = track(so100, rec, noise_px=0.3, intrinsics=False)
    solved = batch_over(so100, rec, tracked, intrinsics=False)
    truth = rec.camera.camera_matrix[0, 0]
    focal = {e.camera_matrix[0, 0] for e in solved.estimates}
    assert len(focal) == 1 and len({e.focal_sigma_px for e in solved.estimates}) == 1  # shared by every frame
    focal, sigma = focal.pop(), solved.estimates[0].focal_sigma_px
    assert abs(focal - truth) < 3 * sigma, ((focal - truth) / sigma, sigma)
    assert sigma <= 1.1 * tracked[-1].focal_sigma_px
    assert_camera_within_its_sigmas(solved.estimates, rec, independent_frames=None)


def smoothed_in_windows(robot, rec, noise_px, window_frames, intrinsics=True, **tracking):
    """rec through the smoother (fidex_graph.solve.smoothing) as a recording's corners, no images: guided
    detection is off, so the images are never looked at. Returned: the episode solved in windows
    of `window_frames`, and the same causal pass solved as one batch."""
    smoother = EpisodeSmoother(robot, rec.camera if intrinsics else None, SIZE,
                               SmoothingOptions(window_frames=window_frames, guided=False),
                               EstimatorConfig(marker_corner_sigma_px=noise_px), TrackerConfig(**tracking))
    blank = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    names = robot.model.joint_names
    for f in rec.frames:
        smoother.add(blank, f.stamp, np.array([f.readings[n] for n in names]),
                     ImageObservations([], f.observations, SIZE, 0.0))
    windowed = smoother.finish()
    smoother.options = SmoothingOptions(window_frames=len(rec.frames), guided=False)  # one batch
    return windowed, smoother.finish()


def test_a_recording_solved_in_windows_equals_the_one_solve_within_its_sigmas(so100):
    """A recording longer than window_frames (here 90 frames in windows of 30: three windows, every
    third frame a keyframe). Each frame's state differs from the one solve's by well under its
    sigma (both hold the same information, counted once); holds the truth within its sigmas; and
    is that frame's, in order: the arm sways by many sigmas from one frame to the next, so a frame
    reported at the wrong place would be far off. The shared calibration and camera agree with the
    one solve's within a fraction of their sigmas, with sigmas no smaller than the one solve's
    would allow (the windows must not count any frame twice) and not much larger."""
    scene, trajectory = sway(so100, 4, 3.0)
    rec = corner_recording(so100, trajectory, scene, np.random.default_rng(7), noise_px=0.3,
                           offsets=np.radians([1.0, -2.0, 0.5, 1.5, -1.0, 2.0]), play=np.full(6, np.radians(0.7)))
    windowed, whole = smoothed_in_windows(so100, rec, 0.3, window_frames=30)
    assert len(windowed.estimates) == len(rec.frames) and all(e.smoothed for e in windowed.estimates)
    assert windowed.batch_iterations > whole.batch_iterations  # the keyframes and three windows were solved
    arm = slice(0, 5)
    w_errors, w_sigmas = errors(so100, windowed.estimates, rec)[:, arm], sigmas(so100, windowed.estimates)[:, arm]
    f_errors, f_sigmas = errors(so100, whole.estimates, rec)[:, arm], sigmas(so100, whole.estimates)[:, arm]
    step = np.abs(np.diff([f.true_angles for f in rec.frames], axis=0))[:, arm]
    assert np.median(step / w_sigmas[1:]) > 3  # a frame's neighbour is far from it by its sigmas
    for z in (w_errors / w_sigmas, f_errors / f_sigmas):
        assert np.mean(np.abs(z) < 3) > 0.95 and 0.4 < np.sqrt(np.mean(z**2)) < 1.4, np.sqrt(np.mean(z**2))
    difference = (w_errors - f_errors) / f_sigmas
    assert np.any(difference != 0)  # the windows were solved, not the whole
    assert np.sqrt(np.mean(difference**2)) < 0.5 and np.abs(difference).max() < 2, np.abs(difference).max()
    assert np.all((w_sigmas > 0.8 * f_sigmas) & (w_sigmas < 1.5 * f_sigmas))
    calibration, one = windowed.calibration, whole.calibration
    assert np.all(np.abs(calibration.offsets - one.offsets) < 0.5 * one.offset_sigmas)
    assert np.all((calibration.offset_sigmas > 0.8 * one.offset_sigmas) &
                  (calibration.offset_sigmas < 1.5 * one.offset_sigmas))
    error = calibration.offsets - rec.offsets
    assert np.all(np.abs(error) <= 3 * calibration.offset_sigmas + np.radians(0.02)), np.degrees(error)
    assert_camera_within_its_sigmas(windowed.estimates, rec, independent_frames=None)


def test_a_bumped_camera_solved_in_windows_has_each_pose_within_its_sigmas(so100):
    """A camera bump half-way through 120 frames solved in windows of 40: each static segment's pose
    fused from the windows that saw it agrees with the truth within its covariance, as every frame's
    state does; and with the one solve's within a fraction of its sigmas (measured: chi2 1.3 and 0.8)."""
    bump = make_transform(axis_angle_to_matrix(np.array([0.0, 1.0, 0.0]), np.radians(1.0)), np.array([0.006, -0.004, 0.0]))
    _, rec = recording(so100, 51, 4.0, noise_px=0.3, bump=(2.0, bump))
    windowed, whole = smoothed_in_windows(so100, rec, 0.3, window_frames=40)
    assert len(windowed.cameras) == len(whole.cameras) >= 2
    for segment, (pose, covariance) in windowed.cameras.items():
        frame = rec.frames[windowed.segments.index(segment) + 5]  # a frame of that segment after the bump's detection
        error = gtsam.Pose3(frame.true_base_T_camera).localCoordinates(gtsam.Pose3(pose))
        assert error @ np.linalg.solve(covariance, error) < 22.5, (segment, error)  # chi2(6) at 99.9 %
        one_pose, one_covariance = whole.cameras[segment]
        difference = gtsam.Pose3(one_pose).localCoordinates(gtsam.Pose3(pose))
        # both from the same corners: apart by well under the one solve's spread (6 dof, 0.7 sigma rms each)
        assert difference @ np.linalg.solve(one_covariance, difference) < 3.0, (segment, difference)
    z = (errors(so100, windowed.estimates, rec) / sigmas(so100, windowed.estimates))[:, :5]
    assert np.mean(np.abs(z) < 3) > 0.95


def test_a_moving_camera_solved_in_windows_equals_the_one_solve_within_its_sigmas(so100):
    """camera_motion="moving" in windows of 30 over 90 frames (a pose per frame, no camera shared
    across windows): the joints and offsets as the one solve's within a fraction of its sigmas, every
    frame's camera within its covariance of the truth."""
    rec = orbiting_camera(so100, 4, 3.0)
    windowed, whole = smoothed_in_windows(so100, rec, 0.3, window_frames=30, camera_motion="moving")
    arm = slice(0, 5)
    difference = (errors(so100, windowed.estimates, rec) - errors(so100, whole.estimates, rec))[:, arm] / \
        sigmas(so100, whole.estimates)[:, arm]
    assert np.any(difference != 0) and np.sqrt(np.mean(difference**2)) < 0.5, np.sqrt(np.mean(difference**2))
    calibration, one = windowed.calibration, whole.calibration
    assert np.all(np.abs(calibration.offsets - one.offsets) < 0.5 * one.offset_sigmas)
    assert_camera_within_its_sigmas(windowed.estimates, rec, independent_frames=len(rec.frames) // 10)


def test_an_unknown_focal_length_solved_in_windows_is_the_one_solves(so100):
    """No intrinsics, windows of 30 over 90 frames: one focal length for the recording, as the one
    solve's within a fraction of its sigma and as sure, and the truth within 3 sigmas."""
    scene, trajectory = sway(so100, 4, 3.0)
    rec = corner_recording(so100, trajectory, scene, np.random.default_rng(5), noise_px=0.3,
                           offsets=np.radians([1.0, -2.0, 0.5, 1.5, -1.0, 2.0]), play=np.full(6, np.radians(0.7)))
    windowed, whole = smoothed_in_windows(so100, rec, 0.3, window_frames=30, intrinsics=False)
    truth = rec.camera.camera_matrix[0, 0]
    focal = {e.camera_matrix[0, 0] for e in windowed.estimates}
    assert len(focal) == 1 and len({e.focal_sigma_px for e in windowed.estimates}) == 1
    focal, sigma = focal.pop(), windowed.estimates[0].focal_sigma_px
    one, one_sigma = whole.estimates[0].camera_matrix[0, 0], whole.estimates[0].focal_sigma_px
    assert abs(focal - one) < 0.5 * one_sigma and 0.8 * one_sigma < sigma < 1.5 * one_sigma, (focal - one, sigma, one_sigma)
    assert abs(focal - truth) < 3 * sigma


def test_a_wrong_detection_is_rejected_and_the_solve_ends_where_the_clean_one_does(so100):
    """One marker 25 px off in one frame: the batch names it among that frame's rejected markers, and
    after the second solve (from the better of its first solution and the causal pass) no frame is
    further than a fifth of its sigma from the batch over the clean recording."""
    _, clean = recording(so100, 61, 2.0, noise_px=0.3)
    _, spoilt = recording(so100, 61, 2.0, noise_px=0.3)
    board = max(spoilt.frames[30].observations, key=lambda o: len(o.marker_ids))
    board.pixels[0] += 25.0
    reference = batch_over(so100, clean, track(so100, clean, noise_px=0.3))
    solved = batch_over(so100, spoilt, track(so100, spoilt, noise_px=0.3))
    assert board.marker_ids[0] in solved.estimates[30].rejected_markers
    assert not any(e.rejected_markers for k, e in enumerate(solved.estimates) if k != 30)
    shift = np.abs(errors(so100, solved.estimates, spoilt) - errors(so100, reference.estimates, clean))
    assert np.all(shift < 0.2 * sigmas(so100, reference.estimates)), (shift / sigmas(so100, reference.estimates)).max()

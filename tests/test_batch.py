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
from test_tracker import SIZE, errors, recording, sigmas, track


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


@pytest.fixture(scope="module")
def synthetic(so100):
    config = EstimatorConfig(marker_corner_sigma_px=0.3)
    _, rec = recording(so100, 3, 6.0, noise_px=0.3)
    tracked = track(so100, rec, noise_px=0.3)
    names = so100.model.joint_names
    frames = [batch.BatchFrame(f.stamp, f.observations, np.array([f.readings[n] for n in names]),
                               np.array([e.joints[n] for n in names]), e.base_T_camera, e.camera_covariance)
              for f, e in zip(rec.frames, tracked)]
    n = len(names)
    prior = batch.ReadingModel(np.zeros(n), np.array(config.offset_prior_sigma_rad),
                               np.full(n, TrackerConfig.play_prior_rad), np.full(n, TrackerConfig.play_prior_sigma_rad))
    solved = batch.solve(so100.model, frames, rec.camera, SIZE, prior, config)
    return rec, tracked, solved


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

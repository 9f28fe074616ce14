"""The calibration `fidex serve --smooth off` keeps from lone frames (fidex_graph.solve.running_calibration),
against synthetic recordings whose offsets and play are known."""

from dataclasses import replace

import numpy as np

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.solve.estimator import estimate_frame
from fidex_graph.solve.running_calibration import RunningCalibration
from fidex_graph.synthetic.recording import corner_recording
from fidex_graph.synthetic.trajectories import Trajectory
from test_tracker import SIZE, in_full_view, sway

NOISE_PX = 0.3
FLOOR_RAD = np.radians(0.01)
ARM = slice(0, 5)


def fuse(robot, rec, fused=None, frames=None):
    config = EstimatorConfig.for_robot(robot, marker_corner_sigma_px=NOISE_PX)
    fused = fused or RunningCalibration(robot.model.joint_names, config, TrackerConfig(), FLOOR_RAD)
    for frame in rec.frames if frames is None else frames:
        known = fused.frame_readings(frame.readings)
        fused.update(estimate_frame(robot.model, frame.observations, rec.camera, SIZE, frame.readings, config, known))
    return fused


def swaying(robot, seed, seconds=4.0, offsets=None):
    scene, trajectory = sway(robot, seed, seconds)
    rng = np.random.default_rng(seed)
    offsets = np.radians(rng.normal(0, 2, 6)) if offsets is None else offsets
    return corner_recording(robot, trajectory, scene, rng, noise_px=NOISE_PX, offsets=offsets,
                            play=np.radians(rng.uniform(0.2, 0.6, 6)))


def test_joints_seen_on_both_sides_of_their_play_get_offset_and_play_apart(so100):
    for seed in (1, 2):
        rec = swaying(so100, seed)
        model = fuse(so100, rec).model()
        offset_error, play_error = model.offsets - rec.offsets, model.play - rec.play
        assert np.all(np.abs(offset_error[ARM]) < np.radians(0.1)), np.degrees(offset_error)
        assert np.all(np.abs(play_error[ARM]) < np.radians(0.1)), np.degrees(play_error)
        assert np.all(np.abs(offset_error[ARM]) <= 3 * model.offset_sigmas[ARM] + np.radians(0.02))
        assert np.all(np.abs(play_error[ARM]) <= 3 * model.play_sigmas[ARM] + np.radians(0.02))


def test_a_still_arm_knows_its_offsets_only_to_within_the_play(so100):
    scene, rng = in_full_view(so100, 3)
    still = Trajectory(np.arange(60) / 30, np.tile(scene.angles, (60, 1)), np.zeros((60, 6)))
    play = np.radians(np.full(6, 0.5))
    rec = corner_recording(so100, still, scene, rng, noise_px=NOISE_PX, offsets=np.radians(rng.normal(0, 2, 6)),
                           play=play)
    fused = fuse(so100, rec)
    model = fused.model()
    assert set(fused.observed_joints) >= set(so100.model.joint_names[:5])
    # The links rest at one stop, offset - play * side from the readings: the estimate lies within the
    # play of the truth, and its sigma, however many frames, does not claim better than the play's spread.
    assert np.all(np.abs(model.offsets - rec.offsets)[ARM] < play[ARM] + np.radians(0.1))
    spread = np.sqrt((TrackerConfig.play_prior_rad**2 + TrackerConfig.play_prior_sigma_rad**2) / 3)
    assert np.all(model.offset_sigmas[ARM] >= 0.9 * spread)


def test_re_homing_restarts_the_calibration_and_it_converges_to_the_new_one(so100):
    rec = swaying(so100, 4, seconds=8.0)
    homed = np.radians([3.0, -4.0, 5.0, 3.0, -3.0, 0.0])  # from frame 90 every arm joint reads degrees off
    names = so100.model.joint_names
    frames = rec.frames[:90] + [replace(f, readings={n: f.readings[n] - h for n, h in zip(names, homed)})
                                for f in rec.frames[90:]]
    fused = fuse(so100, rec, frames=frames[:90])
    assert np.all(np.abs(fused.model().offsets - rec.offsets)[ARM] < np.radians(0.2))
    fuse(so100, rec, fused, frames[90:])
    error = fused.model().offsets - (rec.offsets + homed)
    # It restarted (its count of fused frames with it), the disagreeing frames never fused...
    assert fused.frames <= len(frames) - 90 - RunningCalibration.RESET_AFTER
    # ...and it converged to the new offsets.
    assert np.all(np.abs(error[ARM]) < np.radians(0.2)), np.degrees(error)

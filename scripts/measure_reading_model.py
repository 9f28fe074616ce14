"""Measure how well each estimator recovers the encoder offsets and the gear play.

    python -m scripts.measure_reading_model [--seeds 101,102,...] [--seconds S] [--noise PX] [--play leads|lags|mixed]

Per seed, two corner-level recordings (fidex_graph.synthetic.recording, readings quantised, play
on the side of each link's motion) at 30 Hz with random offsets (2 deg sigma) and play
(0.2-0.6 deg; `--play`: the readings lead the link through its motion, lag behind it, or either,
joint by joint): a waypoint trajectory the camera sees, and the arm swaying about a pose, every
joint reversing. Each recording goes through every estimator of the calibration: the per-frame
solve fused across frames (`fidex serve --smooth off`: fidex_graph.solve.running_calibration),
the fixed-lag tracker (its last frame), the batch started from the tracker's pass, and the motor
map fitted from a vision-only tracker's angles against the readings in degrees. Prints a markdown
table of the median |offset error| and |play error| over the arm joints (the jaw's board is
rarely seen); docs/tracking.md keeps a run's table.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.model.robots import load_robot
from fidex_graph.solve import batch, motor_map
from fidex_graph.solve.estimator import estimate_frame
from fidex_graph.solve.running_calibration import RunningCalibration
from fidex_graph.solve.tracker import FixedLagTracker, TrackedFrame
from fidex_graph.synthetic.recording import corner_recording
from fidex_graph.synthetic.scenes import sample_scene
from fidex_graph.synthetic.trajectories import Trajectory, waypoint_trajectory

SIZE = (1280, 720)
RATE_HZ = 30.0
SIGMA_FLOOR_RAD = np.radians(0.05)  # the fused per-frame calibration's floor
ESTIMATORS = ("per_frame", "tracker", "batch", "motor_map")
PLAY_SIGNS = ("leads", "lags", "mixed")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="101,102,103,104", help="comma-separated (default: %(default)s)")
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each recording (default: %(default)s)")
    parser.add_argument("--noise", type=float, default=0.3, help="corner noise, px (default: %(default)s)")
    parser.add_argument("--play", choices=PLAY_SIGNS, default="mixed",
                        help="whether the readings lead the link, lag it, or either per joint (default: %(default)s)")
    args = parser.parse_args(argv)
    robot = load_robot("so100")
    config = EstimatorConfig.for_robot(robot, marker_corner_sigma_px=args.noise)
    errors = {name: ([], []) for name in ESTIMATORS}
    for seed in (int(s) for s in args.seeds.split(",")):
        for kind in ("waypoints", "sway"):
            rec = _recording(robot, np.random.default_rng([seed, kind == "sway"]), kind, args.seconds, args.noise,
                             args.play)
            started = time.perf_counter()
            for name, (offsets, play, joints) in _calibrations(robot, rec, config).items():
                for kept, value, truth in zip(errors[name], (offsets, play), (rec.offsets, rec.play)):
                    error = np.abs(np.degrees(value[joints] - truth[joints]))
                    kept.extend(error[np.isfinite(error)])  # NaN: not estimated
            print(f"seed {seed} {kind}: {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True)
    print(f"{args.seeds}: waypoints and sway, {args.seconds:g} s at {RATE_HZ:g} Hz, {args.noise:g} px, "
          f"readings {args.play} (play); "
          f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.1f}\n")
    print("| estimator | median abs offset error (deg) | median abs play error (deg) | joints |")
    print("|---|---|---|---|")
    for name, (offset_errors, play_errors) in errors.items():
        play = f"{np.median(play_errors):.3f}" if play_errors else "not estimated"
        print(f"| {name} | {np.median(offset_errors):.3f} | {play} | {len(offset_errors)} |")
    return 0


def _recording(robot, rng, kind, seconds, noise_px, play_sign):
    n = len(robot.model.joints)
    scene = sample_scene(robot, rng)
    if kind == "waypoints":
        trajectory = waypoint_trajectory(robot, rng, seconds, RATE_HZ, seen_by=scene)
    else:  # each joint swaying 0.1 rad about the scene's pose at its own phase, 0.5 Hz
        stamps = np.arange(int(seconds * RATE_HZ)) / RATE_HZ
        argument = 2 * np.pi * 0.5 * stamps[:, None] + rng.uniform(0, 2 * np.pi, n)
        trajectory = Trajectory(stamps, scene.angles + 0.1 * np.sin(argument), 0.1 * np.pi * np.cos(argument))
    offsets, play = np.radians(rng.normal(0, 2, n)), np.radians(rng.uniform(0.2, 0.6, n))
    play *= {"leads": 1.0, "lags": -1.0, "mixed": rng.choice([-1.0, 1.0], n)}[play_sign]
    return corner_recording(robot, trajectory, scene, rng, noise_px=noise_px, offsets=offsets, play=play)


def tracked_then_batch(robot, rec, config) -> tuple:
    """The fixed-lag tracker over the recording (with its readings), then the batch started from it:
    the tracker's last estimate and the batch's calibration (batch.ReadingModel)."""
    names, n = robot.model.joint_names, len(robot.model.joints)
    tracking = TrackerConfig()
    tracker = FixedLagTracker(robot.model, rec.camera, SIZE, config, tracking)
    tracked = [tracker.update(TrackedFrame(f.stamp, f.observations, f.readings)) for f in rec.frames]
    frames = [batch.BatchFrame(f.stamp, f.observations, np.array([f.readings[k] for k in names]),
                               np.array([e.joints[k] for k in names]), e.base_T_camera, e.camera_covariance)
              for f, e in zip(rec.frames, tracked)]
    prior = batch.ReadingModel(np.asarray(config.offset_prior_mean_rad, float),
                               np.asarray(config.offset_prior_sigma_rad, float),
                               np.full(n, tracking.play_prior_rad), np.full(n, tracking.play_prior_sigma_rad))
    return tracked[-1], batch.solve(robot.model, frames, rec.camera, SIZE, prior, config, tracking).calibration


def _calibrations(robot, rec, config):
    """Per estimator: offsets (n,) and play (n,), NaN where not estimated, and the joints scored."""
    names, n = robot.model.joint_names, len(robot.model.joints)
    tracking = TrackerConfig()
    arm = np.arange(n - 1)
    out = {}
    fused = RunningCalibration(names, config, tracking, SIGMA_FLOOR_RAD)
    for f in rec.frames:
        known = fused.frame_readings(f.readings)
        fused.update(estimate_frame(robot.model, f.observations, rec.camera, SIZE, f.readings, config, known))
    model = fused.model()
    out["per_frame"] = (model.offsets, model.play, arm)
    last, solved = tracked_then_batch(robot, rec, config)
    out["tracker"] = (np.array([last.offsets[k] for k in names]), np.array([last.play[k] for k in names]), arm)
    out["batch"] = (solved.offsets, solved.play, arm)
    vision = FixedLagTracker(robot.model, rec.camera, SIZE, config, tracking)
    causal = [vision.update(TrackedFrame(f.stamp, f.observations, None)) for f in rec.frames]
    angles = np.array([[e.joints.get(k, np.nan) for k in names] for e in causal])
    sigmas = np.array([[e.joint_sigmas.get(k, np.inf) for k in names] for e in causal])
    readings_deg = np.degrees([[f.readings[k] for k in names] for f in rec.frames])
    maps = motor_map.fit(angles, sigmas, readings_deg)
    mapped = np.array([j for j in arm if maps[j] is not None], int)
    out["motor_map"] = (np.array([m.offset_rad if m else np.nan for m in maps]),
                        np.array([m.play_rad if m and m.play_rad is not None else np.nan for m in maps]), mapped)
    return out


if __name__ == "__main__":
    raise SystemExit(main())

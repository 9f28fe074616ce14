"""Time the fixed-lag tracker's update and score its accuracy on one long synthetic recording.

    python -m scripts.measure_tracker [--frames N] [--seed K] [--lag S] [--profile FILE]

The recording is the bench's long run (fidex.tools.bench.tracking.long_run): projected corners
of the SO-100 along a waypoint trajectory at 30 Hz, 0.25 px corner noise, readings through
random offsets and play. Every update is timed in CPU (time.process_time, the headline on a
shared machine) and wall time; a cold per-frame solve (fidex_graph.solve.estimator.estimate_frame)
is timed on every 50th frame of the same recording, for the ratio. Prints a markdown table: the
update's median, p90 and p99, the medians of the first and last 1000 frames (flatness), and the
accuracy: joint error against truth (median, p90) and the share of errors within 3 reported
sigmas. `--profile FILE` writes a cProfile of the updates (pstats) to FILE. docs/tracking.md keeps
a run's table.
"""

from __future__ import annotations

import argparse
import cProfile
import platform
import sys
import time

import numpy as np

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.model.robots import load_robot
from fidex_graph.solve.estimator import estimate_frame
from fidex_graph.solve.tracker import FixedLagTracker, TrackedFrame
from fidex_graph.synthetic.recording import corner_recording
from fidex_graph.synthetic.scenes import sample_scene
from fidex_graph.synthetic.trajectories import waypoint_trajectory
from fidex.tools.bench.tracking import CORNER_NOISE_PX, RATE_HZ

COLD_SOLVE_EVERY = 50  # frames between two timed cold per-frame solves


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=10_000, help="frames in the recording (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="the recording's seed [SEED, 8] (default: 0)")
    parser.add_argument("--lag", type=float, default=TrackerConfig.lag_s,
                        help="TrackerConfig.lag_s (default: %(default)s)")
    parser.add_argument("--profile", help="write a cProfile of the updates to this file")
    args = parser.parse_args(argv)
    if args.frames < 1000:
        parser.error("--frames must be at least 1000 (the flatness columns compare the first and last 1000)")

    robot = load_robot("so100")
    rng = np.random.default_rng([args.seed, 8])
    n = len(robot.model.joints)
    scene = sample_scene(robot, rng)
    trajectory = waypoint_trajectory(robot, rng, args.frames / RATE_HZ, RATE_HZ, seen_by=scene)
    recording = corner_recording(robot, trajectory, scene, rng, noise_px=CORNER_NOISE_PX,
                                 offsets=np.radians(rng.normal(0, 2, n)), play=np.radians(rng.uniform(0.5, 1.0, n)))
    camera = scene.camera
    size = (camera.width, camera.height)
    config = EstimatorConfig.for_robot(robot, marker_corner_sigma_px=0.5)
    tracker = FixedLagTracker(robot.model, camera, size, config, TrackerConfig(lag_s=args.lag))

    profiler = cProfile.Profile() if args.profile else None
    cpu, wall, errors, sigmas = [], [], [], []
    for frame in recording.frames:
        started, started_cpu = time.perf_counter(), time.process_time()
        if profiler:
            profiler.enable()
        estimate = tracker.update(TrackedFrame(frame.stamp, frame.observations, frame.readings))
        if profiler:
            profiler.disable()
        cpu.append((time.process_time() - started_cpu) * 1e3)
        wall.append((time.perf_counter() - started) * 1e3)
        if estimate.joints:
            names = robot.model.joint_names
            errors.append([estimate.joints[name] - truth for name, truth in zip(names, frame.true_angles)])
            sigmas.append([estimate.joint_sigmas[name] for name in names])
    if profiler:
        profiler.dump_stats(args.profile)

    cold = []
    for frame in recording.frames[::COLD_SOLVE_EVERY]:
        started_cpu = time.process_time()
        estimate_frame(robot.model, frame.observations, camera, size, frame.readings, config)
        cold.append((time.process_time() - started_cpu) * 1e3)

    errors, sigmas = np.abs(np.array(errors)), np.array(sigmas)
    cpu, wall = np.array(cpu), np.array(wall)
    print(f"{args.frames} frames, seed {args.seed}, lag {args.lag} s; {platform.machine()}, "
          f"Python {platform.python_version()}, {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}\n")
    print("| update (ms) | median | p90 | p99 | first 1000 median | last 1000 median |")
    print("|---|---|---|---|---|---|")
    for name, times in (("CPU", cpu), ("wall", wall)):
        print(f"| {name} | {np.median(times):.2f} | {np.percentile(times, 90):.2f} | {np.percentile(times, 99):.2f} | "
              f"{np.median(times[:1000]):.2f} | {np.median(times[-1000:]):.2f} |")
    print(f"\ncold per-frame solve {np.median(cold):.2f} ms CPU median ({len(cold)} frames): "
          f"update / cold = {np.median(cpu) / np.median(cold):.2f}\n")
    print("| joint error median (deg) | p90 (deg) | within 3 sigma | frames answered |")
    print("|---|---|---|---|")
    print(f"| {np.degrees(np.median(errors)):.4f} | {np.degrees(np.percentile(errors, 90)):.4f} | "
          f"{np.mean(errors <= 3 * sigmas):.4f} | {len(errors)} / {args.frames} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

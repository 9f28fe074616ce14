"""Measure the tracker's motion models against each other on the same rendered recordings.

    python -m scripts.measure_motion_model [--seconds S] [--recordings N] [--seed K]

Renders N recordings of the simulated SO-100 (fidex.tools.bench.tracking.simulated_recording: a
waypoint trajectory through miscalibrated servos with play, the base and a link board covered
for stretches, a camera bump), S seconds each at 30 Hz, and runs the daemon's fixed-lag
estimator over each with `random_walk` and with `constant_velocity` side by side on the same
images and readings. Prints a markdown table: the median and p90 error of the arm joints whose
reported sigma is under 1 degree, the share of arm-joint errors within 3 sigmas, and the process
time per frame (detection included). docs/tracking.md keeps a run's table.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from fidex_graph.graph.config import MOTION_MODELS, EstimatorConfig, TrackerConfig
from fidex_graph.model.robots import load_robot
from fidex.service.frame_sources import Frame
from fidex.service.sim.recorder import record
from fidex.service.state_estimators import FixedLagEstimator
from fidex.tools.bench.tracking import RATE_HZ, simulated_recording

SCORED_SIGMA_DEG = 1.0  # joints the image pins down better than this are scored for error


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="length of each recording (default: %(default)s)")
    parser.add_argument("--recordings", type=int, default=2, help="recordings (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="recording k uses the seed [SEED, 7, k] (default: 0)")
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.recordings < 1:
        parser.error("--seconds must be positive and --recordings at least 1")
    robot = load_robot("so100")
    names = robot.model.joint_names
    arm = np.array([n != robot.facts.gripper_joint for n in names])  # the gripper's jaw is scored apart
    scores = {model: {"error_deg": [], "z": [], "ms": []} for model in MOTION_MODELS}
    for r in range(args.recordings):
        world, trajectory, events = simulated_recording(robot, np.random.default_rng([args.seed, 7, r]), args.seconds)
        config = EstimatorConfig.for_robot(robot)
        with world:
            estimators = {model: FixedLagEstimator(robot, world.camera, config, TrackerConfig(motion_model=model),
                                                   "contour") for model in MOTION_MODELS}
            for frame in record(world, trajectory, RATE_HZ, events):
                for model, estimator in estimators.items():
                    started = time.process_time()
                    result, _ = estimator.process(Frame(frame.image, frame.stamp), frame.readings)
                    scores[model]["ms"].append((time.process_time() - started) * 1e3)
                    _score(scores[model], result.estimate, frame.true_angles, names, arm)
                print(f"recording {r + 1}/{args.recordings}: {frame.index + 1} frames", file=sys.stderr, flush=True)
    print(f"{args.recordings} recordings of {args.seconds:g} s at {RATE_HZ:g} Hz, seed {args.seed}; "
          f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}\n")
    print("| motion model | median error (°) | p90 (°) | within 3σ | process ms per frame |\n|---|---|---|---|---|")
    for model, s in scores.items():
        errors, z, ms = (np.array(s[k]) for k in ("error_deg", "z", "ms"))
        print(f"| {model} | {np.median(errors):.3f} | {np.percentile(errors, 90):.3f} | {np.mean(z < 3):.3f} "
              f"| {np.median(ms):.1f} |")
    return 0


def _score(scores: dict, estimate, true_angles: np.ndarray, names, arm: np.ndarray) -> None:
    if not estimate.joints:
        return
    angles = np.array([estimate.joints[n] for n in names])[arm]
    sigmas = np.array([estimate.joint_sigmas[n] for n in names])[arm]
    errors = np.abs(angles - true_angles[arm])
    scores["error_deg"].extend(np.degrees(errors[sigmas < np.radians(SCORED_SIGMA_DEG)]).tolist())
    scores["z"].extend((errors / sigmas).tolist())


if __name__ == "__main__":
    sys.exit(main())

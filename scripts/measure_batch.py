"""The batch solve of `fidex smooth` at scale: its time and memory against the recording's length,
and its joint error against the causal pass's and single frames' on the same frames.

    python -m scripts.measure_batch [--frames 300,1000,3000] [--seeds 0] [--window N]

Each recording is the corners of the SO-100 along a waypoint trajectory at 30 Hz (0.3 px corner
noise, random offsets and play, readings in radians), fed to `EpisodeSmoother` without images
(guided detection off), so the numbers are the causal pass's and the batch's alone. Each
(frames, seed) runs in a child process for its own peak RSS. `--window` sets
SmoothingOptions.window_frames (default: larger than every recording, one solve). Prints a
markdown table, a row as each recording is done: CPU ms per frame of the causal pass, of
`finish` (the batch and what it prepares: the motor map, the sides held by gravity) and of the
batch solves alone by phase, the batch's LM iterations, peak RSS, and the median arm-joint error of the batch, the
causal pass and per-frame solves (every 10th frame) with the share of batch errors within 3σ.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time

import numpy as np

ARM = slice(0, 5)  # the jaw's board is rarely seen: the gripper is the readings' alone
PER_FRAME_EVERY = 10
NOISE_PX = 0.3


def measure(frames: int, seed: int, window: int) -> dict:
    """One recording through the causal pass and the batch (in this process)."""
    import resource

    from fidex_graph.graph.config import EstimatorConfig
    from fidex_graph.model.robots import load_robot
    from fidex_graph.solve.estimator import estimate_frame
    from fidex_graph.solve.pipeline import ImageObservations
    from fidex_graph.solve.smoothing import EpisodeSmoother, SmoothingOptions
    from fidex_graph.synthetic.recording import corner_recording
    from fidex_graph.synthetic.scenes import sample_scene
    from fidex_graph.synthetic.trajectories import waypoint_trajectory

    robot = load_robot("so100")
    rng = np.random.default_rng([seed, 19])
    n = len(robot.model.joints)
    scene = sample_scene(robot, rng)
    trajectory = waypoint_trajectory(robot, rng, frames / 30, 30, seen_by=scene)
    rec = corner_recording(robot, trajectory, scene, rng, noise_px=NOISE_PX, offsets=np.radians(rng.normal(0, 2, n)),
                           play=np.radians(rng.uniform(0.5, 1.0, n)))
    size = (rec.camera.width, rec.camera.height)
    config = EstimatorConfig(marker_corner_sigma_px=NOISE_PX)
    smoother = EpisodeSmoother(robot, rec.camera, size, SmoothingOptions(window_frames=window, guided=False), config)
    blank = np.zeros((size[1], size[0]), np.uint8)
    names = robot.model.joint_names
    started = time.process_time()
    for f in rec.frames:
        smoother.add(blank, f.stamp, np.array([f.readings[k] for k in names]),
                     ImageObservations([], f.observations, size, 0.0))
    causal_s = time.process_time() - started
    rss_causal = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    started = time.process_time()
    episode = smoother.finish()
    batch_s = time.process_time() - started
    truth = np.array([f.true_angles for f in rec.frames])

    def error(estimates):
        return np.array([[e.joints[k] for k in names] for e in estimates]) - truth[:len(estimates)]

    batch_error, causal_error = error(episode.estimates), error(episode.causal)
    batch_sigma = np.array([[e.joint_sigmas[k] for k in names] for e in episode.estimates])
    every = slice(None, None, PER_FRAME_EVERY)
    alone = [estimate_frame(robot.model, f.observations, rec.camera, size, f.readings, config)
             for f in rec.frames[every]]
    alone_error = np.array([[e.joints[k] for k in names] for e in alone]) - truth[every]
    return {"frames": frames, "seed": seed, "causal_s": causal_s, "batch_s": batch_s,
            "phases_ms": episode.batch_phases_ms, "iterations": episode.batch_iterations,
            "rss_causal_mb": rss_causal, "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "batch_deg": float(np.degrees(np.median(np.abs(batch_error[:, ARM])))),
            "causal_deg": float(np.degrees(np.median(np.abs(causal_error[:, ARM])))),
            "batch_on_alone_frames_deg": float(np.degrees(np.median(np.abs(batch_error[every][:, ARM])))),
            "alone_deg": float(np.degrees(np.median(np.abs(alone_error[:, ARM])))),
            "within_3_sigma": float(np.mean(np.abs(batch_error[:, ARM]) <= 3 * batch_sigma[:, ARM]))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", default="300,1000,3000", help="recording lengths (default: %(default)s)")
    parser.add_argument("--seeds", default="0", help="recording seeds (default: %(default)s)")
    parser.add_argument("--window", type=int, default=0, help="SmoothingOptions.window_frames (default: one solve)")
    parser.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    lengths = [int(x) for x in args.frames.split(",")]
    seeds = [int(x) for x in args.seeds.split(",")]
    if args.child:
        print(json.dumps(measure(lengths[0], seeds[0], args.window or lengths[0])))
        return 0
    window = f"windows of {args.window}" if args.window else "one solve"
    print(f"batch of `fidex smooth` on corner recordings ({window}); {platform.machine()}, "
          f"{len(os.sched_getaffinity(0))} cores, Python {platform.python_version()}\n")
    print("| frames | seed | load | causal ms/frame | finish ms/frame | batch solve ms/frame (build / LM / reject / "
          "marginals / report) | LM iterations | peak RSS MB (after causal) | joint error ° batch / causal / per-frame "
          "(batch on those frames) | batch within 3σ |")
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    for frames in lengths:
        for seed in seeds:
            load = os.getloadavg()[0]
            child = subprocess.run([sys.executable, "-m", "scripts.measure_batch", "--child", "--frames", str(frames),
                                    "--seeds", str(seed), "--window", str(args.window)], capture_output=True, text=True)
            if child.returncode:
                print(child.stderr, file=sys.stderr)
                return 1
            print(_row(json.loads(child.stdout.splitlines()[-1]), load), flush=True)
    return 0


def _row(row: dict, load: float) -> str:
    frames = row["frames"]
    phases = " / ".join(f"{row['phases_ms'].get(k, float('nan')) / frames:.1f}"
                        for k in ("build", "optimise", "reject", "marginals", "report"))
    return (f"| {frames} | {row['seed']} | {load:.1f} | {row['causal_s'] * 1e3 / frames:.1f} | "
            f"{row['batch_s'] * 1e3 / frames:.1f} | {sum(row['phases_ms'].values()) / frames:.1f} ({phases}) | {row['iterations']} | {row['rss_mb']:.0f} "
            f"({row['rss_causal_mb']:.0f}) | {row['batch_deg']:.3f} / {row['causal_deg']:.3f} / "
            f"{row['alone_deg']:.3f} ({row['batch_on_alone_frames_deg']:.3f}) | {row['within_3_sigma']:.1%} |")


if __name__ == "__main__":
    sys.exit(main())

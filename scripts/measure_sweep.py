"""Measure how long the calibration sweep (`fidex calibrate --sweep`) must be.

    python -m scripts.measure_sweep [--seeds 0,1,2] [--cycles 3] [--levels 3] [--share 0.6] [--around-start]

Per seed, one simulated SO-100 (fidex.service.sim.sample_world: servo compliance, gravity, gear
play 0.5-1 deg, offsets 2 deg sigma, the jaw's up to 0.8 rad) is swept in process exactly as
the command sweeps it (fidex.service.excitation stops, the view kept from the world's camera,
each stop ramped at 0.5 rad/s in 20 Hz steps as fidex.service.move_client.ZenohArm streams it,
then settled), two frames rendered at each rest. The sweep of c cycles is the first stops of
the sweep of c + 1, so one sweep of --cycles is solved at the end of every cycle
(fidex.service.sweep.solve_sweep: the causal pass, then the batch). Prints a markdown table of
|estimate - truth| per joint and cycle count: offsets and play in degrees, with the estimate's
sigma, and the medians; the simulated world's play is its backlash half-width, against which the
estimate's magnitude is scored: its sign is how the link rests (one that coasts ahead when its
motor stops reads as a lagging play), not a number the world sets. Then, per joint,
where its link truly rested against what the reading model assumes (the side of the play told by
the readings' history, on a stop): what limits the errors when they stay above the sigmas.

`--corners` runs the same sweeps where the reading model holds exactly (each rest a corner-level
frame, fidex_graph.synthetic.recording, every link on the side it arrived from): how long the
sweep must be once the model describes the arm.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from dataclasses import replace

from fidex_graph.graph.config import EstimatorConfig, TrackerConfig
from fidex_graph.graph.reading_model import play_sides
from fidex_graph.model.robots import load_robot
from fidex_graph.synthetic.recording import corner_recording
from fidex_graph.synthetic.scenes import sample_scene
from fidex_graph.synthetic.trajectories import Trajectory
from fidex.service.excitation import SweepShape
from fidex.service.sim.ramped_arm import RampedArm
from fidex.service.sweep import plan_sweep, run_sweep, solve_sweep
from scripts.measure_reading_model import tracked_then_batch

CORNER_NOISE_PX = 0.3  # --corners: as scripts.measure_reading_model's recordings
STOP_S = 3.0  # --corners: time from one rest to the next (the simulated sweep's 1-3 s)
OBSERVED_SIGMA_DEG = 0.1  # a joint known better than this was seen; the offset prior is 5.7 deg (45.8 the jaw's)


class SteppedArm(RampedArm):
    """The swept arm (service/sim/ramped_arm.py), keeping the true link angles and the readings at each look."""

    def __init__(self, world):
        super().__init__(world)
        self.rests: list[tuple[np.ndarray, np.ndarray]] = []  # (true link angles, readings) at each look

    def look(self, count: int) -> list[tuple[np.ndarray, float]]:
        readings = self.world.encoder_readings()
        self.rests.append((self.world.link_angles(), np.array([readings[n] for n in self.world.robot.model.joint_names])))
        return super().look(count)


def rest_sides(arm: SteppedArm, offsets: np.ndarray, play: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per joint, over the rests where the readings' history tells a side (as the batch tells it):
    the share where the link truly rests on that side of the play (true - reading - offset has the
    sign of -side, the reading model's), and the median |true - reading - offset| / play (1: on a stop)."""
    tracking = TrackerConfig()
    links, readings = (np.array(a) for a in zip(*arm.rests))
    sides, _ = play_sides(readings, tracking.moving_reading_rad, tracking.play_crossed_rad)
    rest = links - readings - offsets
    known = sides != 0
    agree = np.array([np.mean(np.sign(rest[known[:, j], j]) == -sides[known[:, j], j]) if known[:, j].any()
                      else np.nan for j in range(len(play))])
    return agree, np.median(np.abs(rest), axis=0) / play


def measure(robot, seed: int, cycles: int, levels: int, share: float, frames_per_stop: int, balance: bool):
    """Per cycle count c (1..cycles): (offset error, offset sigma, play error, play sigma) (n,) deg, and
    the sweep's simulated seconds and frames; and rest_sides over the whole sweep."""
    from fidex.service.sim import sample_world

    with sample_world(robot, np.random.default_rng(seed)) as world:
        names = robot.model.joint_names
        arm = SteppedArm(world)
        start = arm.reading()
        stops = plan_sweep(robot, world.camera, world.base_T_camera, start, SweepShape(cycles, levels, share),
                           balance=balance)
        began = world.time
        captured = []  # the simulated time and the frame count at the end of each cycle
        per_cycle = len(stops) // cycles

        def progress(done, total, stop):
            if done % per_cycle == 0:
                captured.append(world.time - began)

        frames = run_sweep(arm, arm.look, stops, names, frames_per_stop, progress)
        counts = [len(frames) * (c + 1) // cycles for c in range(cycles)]
        solved = solve_sweep(robot, world.camera, frames, counts)
        truth_offsets, truth_play = world.faults.offsets_rad, world.faults.backlash_rad
        sides = rest_sides(arm, truth_offsets, truth_play)
    rows = []
    for c, calibration in enumerate(solved):
        rows.append((np.degrees(np.abs(calibration.offsets - truth_offsets)), np.degrees(calibration.offset_sigmas),
                     np.degrees(np.abs(np.abs(calibration.play) - truth_play)), np.degrees(calibration.play_sigmas),
                     captured[c], counts[c]))
    return rows, sides


def measure_corners(robot, seed: int, cycles: int, levels: int, share: float, frames_per_stop: int,
                    balance: bool):
    """measure's rows for the same sweep where the reading model holds exactly: corner-level frames
    (fidex_graph.synthetic.recording, 0.3 px noise) of each rest, each link resting on the side it
    arrived from, offsets 2 deg sigma and play 0.5-1 deg as sample_world draws them; solved by
    scripts.measure_reading_model's tracker pass, then the batch."""
    names = robot.model.joint_names
    rng = np.random.default_rng(seed)
    scene = sample_scene(robot, rng)
    offsets, play = np.radians(rng.normal(0, 2, len(names))), np.radians(rng.uniform(0.5, 1.0, len(names)))
    start = dict(zip(names, scene.angles.tolist()))
    stops = [s for s in plan_sweep(robot, scene.camera, scene.base_T_camera, start, SweepShape(cycles, levels, share),
                                   balance=balance) if s.capture]
    angles = np.repeat([[s.targets[n] for n in names] for s in stops], frames_per_stop, axis=0)
    velocities = np.zeros_like(angles)  # the recording's sides follow the velocity's sign, kept while still
    for k, s in enumerate(stops):
        velocities[k * frames_per_stop, names.index(s.joint)] = s.direction
    stamps = (np.repeat(np.arange(len(stops)) * STOP_S, frames_per_stop)
              + np.tile(np.arange(frames_per_stop) * 0.1, len(stops)))
    recording = corner_recording(robot, Trajectory(stamps, angles, velocities), scene, rng,
                                 noise_px=CORNER_NOISE_PX, offsets=offsets, play=play)
    config = EstimatorConfig.for_robot(robot, marker_corner_sigma_px=CORNER_NOISE_PX)
    rows = []
    for c in range(cycles):
        count = len(recording.frames) * (c + 1) // cycles
        _, solved = tracked_then_batch(robot, replace(recording, frames=recording.frames[:count]), config)
        rows.append((np.degrees(np.abs(solved.offsets - offsets)), np.degrees(solved.offset_sigmas),
                     np.degrees(np.abs(solved.play - play)), np.degrees(solved.play_sigmas), stamps[count - 1], count))
    return rows, None


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated world seeds (default: %(default)s)")
    parser.add_argument("--cycles", type=int, default=3, help="longest sweep, in cycles (default: %(default)s)")
    parser.add_argument("--levels", type=int, default=3, help="rest angles per joint (default: %(default)s)")
    parser.add_argument("--share", type=float, default=0.6, help="of each joint's range (default: %(default)s)")
    parser.add_argument("--frames-per-stop", type=int, default=2, help="(default: %(default)s)")
    parser.add_argument("--around-start", action="store_true",
                        help="centre every joint's span on the start pose, not a loaded joint's on its balance")
    parser.add_argument("--corners", action="store_true",
                        help="the same sweeps where the reading model holds exactly (corner-level, no MuJoCo)")
    args = parser.parse_args(argv)
    robot = load_robot("so100")
    names = robot.model.joint_names
    results, sides = {}, {}
    for seed in (int(s) for s in args.seeds.split(",")):
        started = time.perf_counter()
        run = measure_corners if args.corners else measure
        results[seed], sides[seed] = run(robot, seed, args.cycles, args.levels, args.share, args.frames_per_stop,
                                         not args.around_start)
        print(f"seed {seed}: {time.perf_counter() - started:.0f} s wall", file=sys.stderr, flush=True)
    print(f"seeds {args.seeds}; levels {args.levels}, share {args.share:g}, {args.frames_per_stop} frames a stop, "
          f"spans around {'the start' if args.around_start else 'the balance of loaded joints'}; "
          f"{platform.machine()}, {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}, "
          f"Python {platform.python_version()}\n")
    print("| cycles | seed | sweep s (sim) | frames | " + " | ".join(f"{n} offset / play err °" for n in names)
          + " | median offset err ° | median play err ° |")
    print("|---" * (6 + len(names)) + "|")
    for c in range(args.cycles):
        for seed, rows in results.items():
            offset, offset_sigma, play, play_sigma, seconds, frames = rows[c]
            cells = [f"{_pm(o, os_)} / {_pm(p, ps)}" for o, os_, p, ps in zip(offset, offset_sigma, play, play_sigma)]
            print(f"| {c + 1} | {seed} | {seconds:.0f} | {frames} | " + " | ".join(cells)
                  + f" | {np.median(offset):.3f} | {np.median(play):.3f} |")
    for c in range(args.cycles):
        offsets, offset_sigmas, plays = (np.concatenate([rows[c][k] for rows in results.values()]) for k in (0, 1, 2))
        seen = offset_sigmas < OBSERVED_SIGMA_DEG
        print(f"\n{c + 1} cycle(s), {seen.sum()} of {len(seen)} joints observed (offset sigma under "
              f"{OBSERVED_SIGMA_DEG:g} deg): offsets within 0.05 deg {np.sum(offsets[seen] <= 0.05)}, median "
              f"{np.median(offsets[seen]):.3f}, max {offsets[seen].max():.3f} deg; play within 0.05 deg "
              f"{np.sum(plays[seen] <= 0.05)}, median {np.median(plays[seen]):.3f}, max {plays[seen].max():.3f} deg")
    if all(found is None for found in sides.values()):
        return 0
    print("\nWhere the links rested, over each sweep's rests whose side the readings tell: the share on the "
          "reading model's side of the play / the median |true - reading - offset| over the play (1: on a stop)\n")
    print("| seed | " + " | ".join(names) + " |")
    print("|---" * (1 + len(names)) + "|")
    for seed, (agree, depth) in sides.items():
        print(f"| {seed} | " + " | ".join(f"{a:.0%} / {d:.2f}" for a, d in zip(agree, depth)) + " |")
    return 0


def _pm(value: float, sigma: float) -> str:
    return f"{value:.3f}" if np.isnan(sigma) else f"{value:.3f}±{sigma:.3f}"


if __name__ == "__main__":
    sys.exit(main())

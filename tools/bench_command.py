"""`fidex bench`: every method on the same simulated frames, tables and plots out."""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

EXAMPLES = """
tables: state estimation (single images), robustness (occluded boards, the arm upside
down, the base board hidden), extrinsics (against hand-eye calibration), control (naive,
LeRobot's middle pose, one image, the calibration sweep, delta refinement), latency (the
services on loopback Zenoh) and tracking: simulated recordings at 30 Hz with the base board
covered, a link board covered and the camera bumped, scored for each frame alone (per_frame),
the daemon's fixed-lag smoother (fixed_lag) and the batch solve of `fidex smooth` (batch), plus
the smoother's update time over a long run of frames.

examples:
  fidex bench --quick                 5-15 minutes on 2 cores; results in bench-out/
  fidex bench --out /tmp/run --seed 3 the full run (30-60 minutes on 2 cores)
  fidex bench --quick --robot so101   the same rows for the SO-101
  fidex bench --grasp 10 --quick      only the grasp table: 10 puck placements (~40 s each on 2 cores)

Writes DIR/results.json (format in docs/benchmark.md), DIR/REPORT.md and three plots, the grasp
table among them (2 placements in a quick run, 20 in a full one); with --grasp N, that table alone
into DIR/grasp.json, DIR/GRASP.md and DIR/grasp.png instead.
"""


DESCRIPTION = ("Run every method on the same simulated frames and recordings of an arm (MuJoCo, with "
               "backlash, sag, quantised and miscalibrated encoders) and write results.json, REPORT.md and "
               "plots.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="a small run (tracking: one 12 s recording and a 2000-frame long run)")
    parser.add_argument("--out", type=Path, default=Path("bench-out"), help="output folder (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the whole run (default: %(default)s)")
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    parser.add_argument("--grasp", type=int, metavar="N",
                        help="only the grasp table: N puck placements grasped by every calibration (docs/benchmark.md)")


def run(args) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import matplotlib  # noqa: F401  (the report's plots, imported late by write_plots)

        from fidex_graph.model.exoskeleton import SpecError
        from fidex_graph.model.robot_facts import RobotFactsError
        from fidex_graph.model.robot_model import RobotModelError
        from fidex_graph.model.robots import UnknownRobotError, load_robot
        from fidex.tools.bench.control import control
        from fidex.tools.bench.latency import latency
        from fidex.tools.bench.methods import Methods
        from fidex.tools.bench.grasping import grasp_bench
        from fidex.tools.bench.report import write_grasp_plot, write_plots, write_report, write_results
        from fidex.tools.bench.run import BenchSize, extrinsics, robustness, state_estimation, state_rows
        from fidex.tools.bench.tracking import TrackingSize, tracking
    except ModuleNotFoundError as err:
        print(f"fidex bench: needs {err.name}, which is not installed: pip install 'fidex[bench]'", file=sys.stderr)
        return 2

    try:
        robot = load_robot(args.robot)
    except (UnknownRobotError, SpecError, RobotFactsError, RobotModelError) as err:
        print(f"fidex bench: {err}", file=sys.stderr)
        return 2
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        print(f"fidex bench: cannot create {args.out}: {err.strerror}", file=sys.stderr)
        return 2
    if args.grasp is not None and args.grasp < 1:
        print("fidex bench: --grasp must be >= 1", file=sys.stderr)
        return 2
    size = BenchSize.quick() if args.quick else BenchSize.full()
    tracking_size = TrackingSize.quick() if args.quick else TrackingSize.full()
    start = time.perf_counter()

    def progress(stage: str, done: int, total: int) -> None:
        print(f"\r{stage}: {done}/{total}  ({time.perf_counter() - start:.0f} s)", end="\n" if done == total else "",
              file=sys.stderr, flush=True)

    machine = f"{platform.machine()}, {len(os.sched_getaffinity(0))} cores, Python {platform.python_version()}"
    if args.grasp is not None:
        return _grasp_table(args, robot, size.control_sweep, progress, start, machine)
    methods = Methods(robot)
    state = state_estimation(robot, methods, args.seed, size, progress)
    results = {
        "state_estimation": state_rows(state, methods.names),
        "robustness": robustness(robot, methods, args.seed, size, progress),
        "extrinsics": extrinsics(robot, methods, args.seed, size, progress),
        "control": control(robot, args.seed, size.control_worlds, size.control_targets_per_world, progress,
                           size.control_sweep),
        "latency": latency(robot, args.seed, size.latency_frames, progress),
        "tracking": tracking(robot, args.seed, tracking_size, progress),
        "grasp": grasp_bench(robot, args.seed, size.grasp_placements, progress, size.control_sweep).as_json(),
        "corner_noise_px": state.corner_noise_px,
        "recovered_corner_noise_px": state.recovered_noise_px,
        "robot": robot.name,
        "seed": args.seed,
        "quick": args.quick,
        "machine": machine,
        "date": datetime.date.today().isoformat(),
        "seconds": round(time.perf_counter() - start, 1),
    }
    header = (f"{'Quick' if args.quick else 'Full'} run, seed {args.seed}, {results['date']}, {results['machine']}, "
              f"{results['seconds']:.0f} s. Simulated {robot.name} (MuJoCo), 1280x720, f = 900 px.")
    paths = [write_results(args.out, results), write_report(args.out, results, header),
             *write_plots(args.out, state, methods.names), write_grasp_plot(args.out, results["grasp"]["rows"])]
    print(open(paths[1]).read())
    print("wrote " + ", ".join(str(p) for p in paths), file=sys.stderr)
    return 0


def _grasp_table(args, robot, sweep, progress, start: float, machine: str) -> int:
    """`--grasp N`: the grasp table alone, into DIR/grasp.json and DIR/GRASP.md."""
    from fidex.tools.bench.grasping import grasp_bench
    from fidex.tools.bench.report import write_grasp_plot, write_grasp_report, write_results

    table = grasp_bench(robot, args.seed, args.grasp, progress, sweep)
    seconds = time.perf_counter() - start
    header = (f"{'Quick' if args.quick else 'Full'} sweep, seed {args.seed}, {datetime.date.today().isoformat()}, "
              f"{machine}, {seconds:.0f} s. Simulated {robot.name} (MuJoCo), 1280x720, f = 900 px. Worlds passed "
              f"over: {table.unreachable} with the puck out of the plan's reach, {table.unseen} with the puck not "
              "located by the start image.")
    paths = [write_results(args.out, {"grasp": table.rows, "unreachable": table.unreachable, "unseen": table.unseen,
                                      "trials": table.trials,
                                      "robot": robot.name, "seed": args.seed, "quick": args.quick,
                                      "machine": machine, "seconds": round(seconds, 1)}, "grasp.json"),
             write_grasp_report(args.out, table.as_json(), header), write_grasp_plot(args.out, table.rows)]
    print(paths[1].read_text())
    print("wrote " + ", ".join(str(p) for p in paths), file=sys.stderr)
    return 0

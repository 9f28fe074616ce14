"""`fidex demo`: the simulated arm, its actuator and the estimator as separate processes, targets
reached three ways (naive, calibrated, calibrated + delta refinement), then one grasp of the puck."""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import zenoh

from fidex_graph.model.exoskeleton import SpecError
from fidex_graph.model.objects import load_objects
from fidex_graph.model.robots import UnknownRobotError, load_robot
from fidex.service.frame_sources import SourceError, camera_info
from fidex.service.move_client import MoveError, StateWatch, ZenohArm, estimator_calibration
from fidex.service.zenoh_args import ZenohConfigError, add_zenoh_arguments, default_listen, describe_error, zenoh_config
from fidex.tools.cli_shell import stop_on_signals
from fidex.tools.demo.grasping import GraspResult, grasp_object
from fidex.tools.demo.overlay import tile_strip
from fidex.tools.demo.processes import ChildFailed, Children
from fidex.tools.demo.run import DemoError, DemoRun, DemoStopped, Observer, Outcome, summary_rows
from fidex.tools.demo.targets import pick_targets
from fidex.tools.sim_command import DEFAULT_SEED

STARTUP_S = 120.0  # the services have this long to come up

EXAMPLES = """
examples:
  fidex demo                        three targets, live picture in fidex-demo/live.png
  fidex demo --headless --seconds 60   for CI: plain progress lines, stop after a minute
  fidex demo --targets 5 --seed 3 --out /tmp/demo
  fidex demo --grasp none            the targets only (no object on the table)

Starts `fidex sim` (the simulated SO-100 with backlash, sag and miscalibrated encoders),
`fidex actuate --backend sim-world` and `fidex serve --camera-source zenoh` as separate
processes on one Zenoh network, whose router this command holds on tcp/127.0.0.1:7447 (-l to
change it): any Zenoh program connecting there sees every fidex key, encoders included.
After the targets the arm picks the object up as `fidex grasp NAME --refine` does, judged by
the world's truth: lifted 3 cm or more and still held 2 s later.
Writes demo.png (one row per target: naive, calibrated, calibrated + delta; green the target,
magenta fidex's estimate), summary.md and summary.json, and the services' logs, to --out.
Ctrl-C stops the run and every process cleanly; the results so far are kept.
"""


DESCRIPTION = ("Run the simulated arm (the SO-100 by default), the actuator and the estimator as separate "
               "processes and move the arm to targets three ways, scored against the simulation's truth.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    parser.add_argument("--targets", type=int, default=3, help="targets to reach (default: %(default)s)")
    parser.add_argument("--seconds", type=float, metavar="N",
                        help="stop after N s, keeping the results so far (default: run every target)")
    parser.add_argument("--headless", action="store_true",
                        help="no live picture (live.png): progress as plain lines only, for CI and logs")
    parser.add_argument("--out", type=Path, default=Path("fidex-demo"),
                        help="folder for the pictures, the summary and the logs (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="world and targets (default: %(default)s)")
    parser.add_argument("--resolution", default="1280x720", metavar="WxH",
                        help="camera image size (default: %(default)s)")
    parser.add_argument("--fps", type=float, default=10.0, help="camera frame-rate cap (default: %(default)s)")
    parser.add_argument("--grasp", default="puck", metavar="NAME",
                        help="the object stood on the table and grasped at the end, a name under robots/objects/; "
                             "none: no object, no grasp (default: %(default)s)")
    add_zenoh_arguments(parser, mode="router", identity="commander")  # the services connect to it as clients


def run(args) -> int:
    try:
        robot = load_robot(args.robot)
        args.grasp_spec = None if args.grasp == "none" else _one_object(args.grasp, robot)
        if args.targets < 1 or (args.seconds is not None and args.seconds <= 0) or args.fps <= 0:
            raise ValueError("--targets must be >= 1, --seconds and --fps positive")
        config = zenoh_config(args)
        endpoint = _local_endpoint((args.listen or default_listen(args))[0])
        args.out.mkdir(parents=True, exist_ok=True)
    except (ValueError, UnknownRobotError, SpecError, ZenohConfigError, OSError) as err:
        print(f"fidex demo: {err}", file=sys.stderr)
        return 2
    stop = threading.Event()
    restore = stop_on_signals(stop)
    started = time.monotonic()
    deadline = started + args.seconds if args.seconds else float("inf")
    say = _Progress(started)
    try:
        try:
            session = zenoh.open(config)
        except zenoh.ZError as err:
            print(f"fidex demo: cannot open the Zenoh router on {endpoint}: {describe_error(err)} "
                  "(another fidex serve or demo there? -l picks another endpoint)", file=sys.stderr)
            return 1
        with session:
            children = Children(args.out / "logs")

            def check() -> None:
                children.check()
                if stop.is_set():
                    raise DemoStopped("interrupted")
                if time.monotonic() > deadline:
                    raise DemoStopped(f"--seconds {args.seconds:g} reached")

            try:
                return _demo(args, robot, session, endpoint, children, check, say)
            finally:  # while the router still runs, so each service can say goodbye on it
                codes = children.stop()
                if codes:
                    say("services stopped (" + ", ".join(f"{name} exit {code}" for name, code in codes.items())
                        + ")")
    finally:
        restore()


def _demo(args, robot, session, endpoint, children, check, say) -> int:
    client = ["-m", "client", "-e", endpoint] + (["--secure", str(args.secure.resolve())] if args.secure else [])
    say(f"Zenoh router on {endpoint}; logs in {args.out / 'logs'}")
    robot_arg = ["--robot", str(robot.folder)]
    spec = args.grasp_spec
    objects = [] if spec is None else ["--objects", str(spec.source.parent)]
    for name, fidex_args in (("world", ["sim", *robot_arg, "--seed", str(args.seed), "--resolution", args.resolution,
                                        "--fps", str(args.fps), *objects]),
                             ("actuator", ["actuate", *robot_arg, "--backend", "sim-world"]),
                             ("estimator", ["serve", *robot_arg, "--camera-source", "zenoh", *objects])):
        child = children.start(name, [*fidex_args, *client])
        say(f"started the {name}: fidex {' '.join(fidex_args)} (pid {child.process.pid})")
    outcomes: list[Outcome] = []
    grasped: GraspResult | None = None
    stopped = None
    arm = watch = observer = None
    try:
        camera = _wait(lambda: camera_info(session, robot.name), check, "the world's camera")
        say(f"world up: camera {camera.width}x{camera.height}")
        arm, watch = ZenohArm(session, robot.name), StateWatch(session, robot.name)
        observer = Observer(session, robot.name)
        calibration = _wait(lambda: _calibrated(session, robot.name), check, "the estimator's calibration")
        say(f"estimator calibrated ({calibration.frames} image{'s' if calibration.frames > 1 else ''}): offsets "
            + ", ".join(f"{n} {np.degrees(v):+.2f}" for n, v in calibration.offsets.items()) + " deg")
        truth = observer.truth()
        names = robot.model.joint_names
        start = np.array([truth.joints[n] for n in names])
        targets = pick_targets(robot, start, truth.base_T_camera, camera, args.targets,
                               np.random.default_rng([args.seed, 1]))
        start_command = arm.reading()
        demo = DemoRun(robot, arm, watch, observer, camera, check)

        def report(outcome: Outcome) -> None:
            delta = outcome.way == "calibrated + delta"
            say(f"target {outcome.target}/{len(targets)}  {outcome.way:<18} end effector {outcome.ee_trans_mm:5.1f} mm "
                f"{outcome.ee_rot_deg:4.1f} deg, worst joint {outcome.max_joint_deg:4.1f} deg"
                + (f" ({outcome.corrections} correction{'s' if outcome.corrections != 1 else ''})" if delta else ""))
            if not args.headless:
                _write_png(args.out / "live.png", outcome.image)

        for index, target in enumerate(targets, 1):
            demo.reach(index, target, start_command, calibration.offsets, calibration.play, report, outcomes)
            _write_results(args, outcomes, None, None)
        if spec is not None:
            say(f"grasping the {spec.name}")
            grasped = grasp_object(session, arm, watch, observer, robot, spec, check, say)
            say(grasped.line())
    except DemoStopped as why:
        stopped = str(why)
        say(f"stopping: {stopped}")
    except (ChildFailed, DemoError, MoveError, SourceError, ValueError) as err:
        print(f"fidex demo: {err}", file=sys.stderr)
        _write_results(args, outcomes, grasped, f"failed: {err}")
        return 1
    finally:
        for entity in (arm, watch, observer):
            if entity is not None:
                entity.close()
    _write_results(args, outcomes, grasped, stopped)
    print(_table(summary_rows(outcomes)) if outcomes else "no target reached")
    if grasped is not None:
        print(grasped.line())
    say(f"wrote {args.out / 'demo.png'}, {args.out / 'summary.md'}, {args.out / 'summary.json'}"
        if outcomes else f"wrote {args.out / 'summary.md'}, {args.out / 'summary.json'} (no target reached)")
    return 130 if stopped == "interrupted" else 0


def _one_object(name: str, robot):
    specs = load_objects([name], robot)
    if len(specs) != 1:
        raise ValueError(f"--grasp {name!r} names {len(specs)} objects: the demo grasps one")
    return specs[0]


# ------------------------------------------------------------------ waiting for the services


def _wait(attempt, check, what: str):
    """attempt() until it returns something, calling check() between tries; DemoError after STARTUP_S."""
    deadline = time.monotonic() + STARTUP_S
    while time.monotonic() < deadline:
        check()
        got = attempt()
        if got is not None:
            return got
        time.sleep(0.2)
    raise DemoError(f"{what} did not come up within {STARTUP_S:g} s (see the logs)")


def _calibrated(session: zenoh.Session, robot: str):
    try:
        return estimator_calibration(session, robot, timeout_s=1.0)
    except MoveError:  # not up yet, or no image with encoder readings yet
        return None


# ------------------------------------------------------------------ output


class _Progress:
    def __init__(self, started: float):
        self._started = started

    def __call__(self, line: str) -> None:
        print(f"[{time.monotonic() - self._started:6.1f} s] {line}", file=sys.stderr, flush=True)


def _local_endpoint(listen: str) -> str:
    """Where this host's children reach a router listening on `listen`."""
    for anywhere in ("0.0.0.0", "[::]"):
        listen = listen.replace(anywhere, "127.0.0.1")
    return listen


def _table(rows: list[dict]) -> str:
    lines = ["| way | targets | end effector (median) | worst joint (median) | corrections (mean) |",
             "|---|---|---|---|---|"]
    lines += [f"| {r['way']} | {r['targets']} | {r['ee_trans_mm']:.1f} mm, {r['ee_rot_deg']:.2f}° | "
              f"{r['max_joint_deg']:.2f}° | {r['corrections']:.1f} |" for r in rows]
    return "\n".join(lines)


def _write_results(args, outcomes: list[Outcome], grasped: GraspResult | None, stopped: str | None) -> None:
    """summary.json, summary.md and demo.png for the outcomes so far, each replaced whole."""
    rows = summary_rows(outcomes)
    summary = {"schema": "fidex.demo/1", "seed": args.seed, "targets_asked": args.targets, "stopped": stopped,
               "summary": rows, "grasp": None if grasped is None else grasped.as_json(),
               "outcomes": [{"target": o.target, "way": o.way, "ee_trans_mm": o.ee_trans_mm,
                             "ee_rot_deg": o.ee_rot_deg, "max_joint_deg": o.max_joint_deg,
                             "joint_errors_deg": o.joint_errors_deg, "corrections": o.corrections} for o in outcomes]}
    _write_text(args.out / "summary.json", json.dumps(summary, indent=2) + "\n")
    note = (f"\n{grasped.line()}\n" if grasped else "") + (f"\nStopped early: {stopped}.\n" if stopped else "")
    _write_text(args.out / "summary.md", f"# fidex demo (seed {args.seed})\n\n{_table(rows)}\n{note}")
    if outcomes:  # one row per target, its ways in the order reached
        targets = sorted({o.target for o in outcomes})
        _write_png(args.out / "demo.png", tile_strip([[o.image for o in outcomes if o.target == t] for t in targets]))


def _write_text(path: Path, text: str) -> None:
    _replace(path, text.encode())


def _write_png(path: Path, image: np.ndarray) -> None:
    ok, png = cv2.imencode(".png", image)
    if ok:
        _replace(path, png.tobytes())


def _replace(path: Path, data: bytes) -> None:
    """Write beside, then rename: a crash leaves the old file or the new, never half of one."""
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(data)
    os.replace(partial, path)

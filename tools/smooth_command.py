"""`fidex smooth`: a recording in, every frame's state, the camera and the calibration out."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from fidex.tools.smooth import PER_EPISODE

EXAMPLES = """
examples:
  fidex smooth arm.mp4 --camera cam.yaml --encoders readings.jsonl --out smoothed/
  fidex smooth frames/ --camera cam.yaml                 a folder of images (30 fps unless --fps)
  fidex smooth ~/lerobot/so100_pick --episodes 0,3-5 --out smoothed/ --overlay
  fidex smooth ~/lerobot/so100_pick --write-dataset ~/lerobot/so100_pick_fidex
  fidex smooth ~/lerobot/so100_pick --ray auto           episodes as Ray tasks (pip install 'fidex[ray]')
  fidex smooth arm.mp4 --camera cam.yaml --causal        the daemon's causal filter, frame by frame
  fidex smooth arm.mp4 --camera cam.yaml --rerun         and smooth-out/rerun.rrd (`rerun smooth-out/rerun.rrd`)

Each frame's state uses the whole recording (a batch solve), unless --causal. Writes, per
episode: states.jsonl (one `fidex estimate` object a frame, with `frame` and `stamp`),
summary.json, joints.png and with --overlay overlay.mp4; for a LeRobot dataset each episode in
DIR/episode_NNNNNN/ and DIR/motor_map.json, the map from the dataset's readings to URDF angles
that `fidex calibrate --motor-map` reads. Formats: docs/smooth.md.
"""


DESCRIPTION = ("Estimate every frame of a recording with all the others: joint angles, the camera, the "
               "encoder offsets and the gears' play, and for a LeRobot dataset the motor map of its "
               "readings.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("input", help="a video (MP4, MKV, MOV, AVI), a folder or glob of images, or a "
                                      "LeRobotDataset root")
    parser.add_argument("--robot", default="so100", help="robot name under robots/ or a folder (default: so100)")
    parser.add_argument("--camera", type=Path, metavar="CAMERA.yaml",
                        help="OpenCV calibration YAML; without it the focal length is estimated over the recording")
    parser.add_argument("--encoders", type=Path, metavar="FILE.jsonl",
                        help="a video's or images' readings: one {joint: rad} object a frame, as `fidex estimate`")
    parser.add_argument("--out", type=Path, default=Path("smooth-out"), help="output folder (default: %(default)s)")
    parser.add_argument("--causal", action="store_true",
                        help="only the causal filter `fidex serve` runs: each state from the frames up to it")
    parser.add_argument("--overlay", action="store_true", help="also write overlay.mp4: the state drawn on each frame")
    parser.add_argument("--objects", metavar="NAMES", default="",
                        help="also locate these objects (names under robots/objects, comma-separated, or all): "
                             "each frame's states.jsonl line gains \"objects\", one pose per static stretch")
    parser.add_argument("--camera-motion", choices=("static", "moving"), default="static",
                        help="static: one camera pose (a bump starts a new one); moving: a pose per frame "
                             "(default: %(default)s)")
    parser.add_argument("--episodes", metavar="LIST", help="a dataset's episodes, e.g. 0,3-5 (default: all)")
    parser.add_argument("--video-key", metavar="KEY", help="a dataset's camera (default: the first one)")
    parser.add_argument("--fps", type=float, help="frame rate of a folder of images (default: 30)")
    parser.add_argument("--write-dataset", type=Path, metavar="OUT",
                        help="write a copy of the dataset with observation.state.fidex and "
                             "observation.state.fidex_sigma added (the input is never modified)")
    parser.add_argument("--workers", type=int, default=len(os.sched_getaffinity(0)), metavar="N",
                        help="episodes at once, in processes on this machine (default: the cores, %(default)s)")
    parser.add_argument("--ray", metavar="ADDRESS", help="run episodes as Ray tasks on the cluster at ADDRESS, or "
                                                         "'auto' (a local one if none runs)")
    parser.add_argument("--rerun", nargs="?", const=PER_EPISODE, metavar="ADDRESS|FILE.rrd",
                        help="also a Rerun view of each episode: bare, rerun.rrd beside its states.jsonl; FILE.rrd "
                             "(one episode); or sent to the viewer at HOST:PORT or a rerun+http:// URL "
                             "(pip install 'fidex[viz]', docs/rerun.md)")


def run(args) -> int:
    from fidex_graph.vision.camera import CameraError, load_camera_yaml
    from fidex_graph.model.exoskeleton import SpecError
    from fidex_graph.recordings import DATASET_UNITS, RecordingError, open_recording
    from fidex_graph.model.robot_model import RobotModelError
    from fidex_graph.model.objects import UnknownObjectError, load_objects
    from fidex_graph.model.robots import UnknownRobotError, load_robot
    from fidex.service.rerun_view import RerunUnavailable
    from fidex.tools.smooth.episode import EpisodeJob
    from fidex.tools.smooth.progress import Progress
    from fidex.tools.smooth.runner import InProcess, Processes, Ray, SmoothFailure
    from fidex.tools.smooth import merge

    if args.workers < 1:
        print("fidex smooth: --workers must be >= 1", file=sys.stderr)
        return 2
    try:
        import matplotlib  # noqa: F401  joints.png; found now rather than after the first episode's work
    except ImportError:
        print("fidex smooth: needs matplotlib, which is not installed: pip install 'fidex[smooth]'", file=sys.stderr)
        return 2
    try:
        _check_rerun(args.rerun)
        robot = load_robot(args.robot)
        if args.objects:
            load_objects(args.objects, robot)  # a bad name is one line now, not one per episode later
        if args.camera:
            load_camera_yaml(args.camera)  # a bad file is one line now, not one per episode later
        episodes = open_recording(args.input, encoders=args.encoders, video_key=args.video_key,
                                  episodes=args.episodes, fps=args.fps)
        if args.rerun and args.rerun.endswith(".rrd") and len(episodes) > 1:
            raise RecordingError(f"--rerun {args.rerun}: {len(episodes)} episodes, one file; give --rerun alone "
                                 "(rerun.rrd in each episode's folder) or a viewer's address")
        if args.write_dataset and not all(e.index is not None for e in episodes):
            raise RecordingError("--write-dataset needs a LeRobotDataset as input")
        if args.write_dataset and not (episodes[0].reading_names and episodes[0].reading_units == DATASET_UNITS):
            raise RecordingError(f"{args.input}: --write-dataset needs the dataset's named readings "
                                 "(observation.state) to map the smoothed angles into")
        args.out.mkdir(parents=True, exist_ok=True)
    except (RecordingError, CameraError, UnknownRobotError, UnknownObjectError, SpecError, RobotModelError,
            RerunUnavailable) as err:
        print(f"fidex smooth: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"fidex smooth: cannot create {args.out}: {err.strerror}", file=sys.stderr)
        return 2
    dataset = any(e.index is not None for e in episodes)
    jobs = [EpisodeJob(e, args.robot, args.camera, args.out / e.name if dataset else args.out, args.causal,
                       args.overlay, args.camera_motion, rerun=args.rerun, objects=args.objects) for e in episodes]
    progress = Progress(sys.stderr, sum(e.frame_count for e in episodes), len(jobs))
    try:
        pool = Ray(args.ray) if args.ray else (Processes(min(args.workers, len(jobs))) if args.workers > 1 and
                                                len(jobs) > 1 else InProcess(progress.frames))
    except SmoothFailure as err:
        print(f"fidex smooth: {err.reason}", file=sys.stderr)
        return 2
    outcomes, failures = [], []
    started = time.perf_counter()
    try:
        for job, outcome in pool.run(jobs):
            if isinstance(outcome, SmoothFailure):
                failures.append(outcome)
                progress.failed(job.episode, outcome.reason)
            else:
                outcomes.append(outcome)
                progress.done(job.episode, outcome.summary)
    finally:
        pool.close()
    progress.finish(time.perf_counter() - started)
    in_dataset_units = dataset and outcomes and episodes[0].reading_units == DATASET_UNITS
    maps = merge.combined_maps(outcomes, len(robot.model.joints)) if in_dataset_units else None
    if maps is not None:
        merge.write_motor_map(args.out / "motor_map.json", robot, maps, args.input)
    if args.write_dataset and maps is not None:
        try:
            merge.write_dataset(Path(args.input), args.write_dataset, outcomes, episodes, maps)
        except RecordingError as err:
            print(f"fidex smooth: {err}", file=sys.stderr)
            return 1
    (args.out / "run.json").write_text(json.dumps({
        "input": args.input, "episodes": [o.name for o in outcomes], "failed": {f.name: f.reason for f in failures},
        "frames": int(np.sum([o.summary["frames"] for o in outcomes])) if outcomes else 0,
        "seconds": round(time.perf_counter() - started, 2)}, indent=2) + "\n")
    return 1 if failures else 0


def _check_rerun(target: str | None) -> None:
    """rerun-sdk installed and the viewer listening, before any work (RerunUnavailable: one line)."""
    if target is None:
        return
    from fidex.service.rerun_view import check_viewer

    check_viewer(None if target == PER_EPISODE or target.endswith(".rrd") else target)

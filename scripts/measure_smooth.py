"""Measure `fidex smooth` end to end: frames per second and peak memory, a recording and one 10x longer.

    python -m scripts.measure_smooth [--seconds S] [--longer K] [--seed N] [--keep DIR]

Renders the bench's tracking recordings of the simulated SO-100 (1280x720, 30 Hz: covered
boards, a camera bump; fidex.tools.bench.tracking.simulated_recording) of S and K*S seconds,
writes each as H.264 (libx264, yuv420p, CRF 23, GOP 30) with its readings beside it, then runs
`fidex smooth VIDEO --camera --encoders` on each in a child process and reads the child's wall
time and peak resident memory (getrusage). Prints a markdown table; docs/smooth.md keeps a run's.
Rendering is not timed; the smooth is, end to end (decode, detect, track, batch solve, write
states.jsonl, summary.json and joints.png).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from fidex_graph.vision.camera import save_camera_yaml
from fidex_graph.model.robots import load_robot
from fidex.service.sim.recorder import record
from fidex.tools.bench.tracking import RATE_HZ, simulated_recording

H264_OPTIONS = {"crf": "23", "g": "30"}


def write_recording(folder: Path, seconds: float, seed: int) -> tuple[Path, Path, Path, int]:
    """Render and encode one recording, frame by frame (never all frames in memory)."""
    robot = load_robot("so100")
    names = robot.model.joint_names
    world, trajectory, events = simulated_recording(robot, np.random.default_rng([seed, 7, 0]), seconds)
    video, readings, camera = folder / "arm.mp4", folder / "readings.jsonl", folder / "camera.yaml"
    count = 0
    with world, av.open(str(video), "w") as container, readings.open("w") as lines:
        save_camera_yaml(camera, world.camera)
        stream = container.add_stream("libx264", rate=Fraction(int(RATE_HZ)), options=H264_OPTIONS)
        stream.codec_context.pix_fmt = "yuv420p"
        for frame in record(world, trajectory, RATE_HZ, events):
            if count == 0:
                stream.codec_context.height, stream.codec_context.width = frame.image.shape[:2]
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame.image), format="bgr24")))
            lines.write(json.dumps({n: float(frame.readings[n]) for n in names}) + "\n")
            count += 1
            if count % 300 == 0:
                print(f"  rendered {count} frames", file=sys.stderr, flush=True)
        container.mux(stream.encode())
    return video, readings, camera, count


def smooth(video: Path, readings: Path, camera: Path, out: Path) -> tuple[float, float, int]:
    """(wall s, peak RSS MB, exit code) of one `fidex smooth` in a child process."""
    started = time.perf_counter()
    child = subprocess.Popen([sys.executable, "-m", "fidex.tools.cli", "smooth", str(video), "--camera", str(camera),
                              "--encoders", str(readings), "--out", str(out)], stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(child.pid, 0)
    child.returncode = os.waitstatus_to_exitcode(status)
    return time.perf_counter() - started, usage.ru_maxrss / 1024, child.returncode


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=10.0, help="the short recording (default: %(default)s s)")
    parser.add_argument("--longer", type=float, default=10.0, help="the long one is this many times longer "
                                                                    "(default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="recording seed (default: %(default)s)")
    parser.add_argument("--keep", type=Path, help="keep the recordings and outputs here (default: a temporary folder)")
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.longer < 1:
        parser.error("--seconds must be positive and --longer at least 1")
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        root = args.keep or Path(scratch)
        for seconds in (args.seconds, args.seconds * args.longer):
            folder = root / f"{seconds:g}s"
            folder.mkdir(parents=True, exist_ok=True)
            print(f"rendering {seconds:g} s", file=sys.stderr, flush=True)
            video, readings, camera, frames = write_recording(folder, seconds, args.seed)
            print(f"smoothing {frames} frames", file=sys.stderr, flush=True)
            wall, rss, code = smooth(video, readings, camera, folder / "out")
            if code != 0:
                print(f"measure_smooth: fidex smooth exited {code} on {video}", file=sys.stderr)
                return 1
            rows.append((seconds, frames, wall, rss))
    print(f"`fidex smooth` on 1280x720 H.264, seed {args.seed}; {platform.processor() or platform.machine()}, "
          f"{len(os.sched_getaffinity(0))} cores, load {os.getloadavg()[0]:.1f} at the end\n")
    print("| recording | frames | wall s | frames/s | peak RSS (MB) |\n|---|---|---|---|---|")
    for seconds, frames, wall, rss in rows:
        print(f"| {seconds:g} s | {frames} | {wall:.1f} | {frames / wall:.1f} | {rss:.0f} |")
    print(f"\npeak RSS of the long recording: {rows[-1][3] / rows[0][3]:.2f}x the short one's")
    return 0


if __name__ == "__main__":
    sys.exit(main())

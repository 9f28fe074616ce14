"""Measure video decoding for recordings: PyAV's per-frame cost for H.264 and AV1 at 1280x720.

    python -m scripts.measure_decode [--seconds S] [--fps F] [--seed N] [--repeats R]

Renders S seconds of the simulated SO-100 moving (fidex.service.sim, 1280x720, the arm commanded
along sinusoids, one render per 1/F s of physics), encodes them as LeRobot does (yuv420p, GOP 2,
CRF 30; libx264, and libsvtav1 at preset 12) and also as a camera or phone would (libx264 with its
default GOP 250 and B-frames), then decodes each file every way in the table, fastest of R runs:
  threads   the stream's thread_type (NONE: one thread; SLICE, FRAME, AUTO: FFmpeg's threads)
  decode    ms per frame to decode only (frames kept as FFmpeg's yuv420p)
  + bgr24   ms per frame to decode and convert with to_ndarray(format="bgr24")
  + cv2     the same conversion done by cv2.cvtColor(COLOR_YUV2BGR_I420) on to_ndarray()'s planes
  cpu       process CPU ms per frame of the "+ bgr24" run (all threads)
  recording ms per frame through fidex_graph.recordings (VideoEpisode.frames(), and a DatasetEpisode
            of a v3.0 dataset holding the same frames for the LeRobot encodings)
Progress goes to stderr, markdown to stdout; docs/recordings.md keeps a run's table.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import av
import cv2
import numpy as np

from fidex_graph.recordings.lerobot_dataset import DatasetEpisode, EpisodeEntry
from fidex_graph.recordings.video import VideoEpisode, probe_video
from fidex_graph.model.robots import load_robot
from fidex.service.sim_loading import load_sim

THREAD_TYPES = ("NONE", "SLICE", "FRAME", "AUTO")
ENCODINGS = {  # name: (codec, options)
    "H.264 (LeRobot: GOP 2, CRF 30)": ("libx264", {"g": "2", "crf": "30"}),
    "H.264 (camera: GOP 250, B-frames)": ("libx264", {"crf": "23"}),
    "AV1 (LeRobot: SVT-AV1 preset 12, GOP 2, CRF 30)": ("libsvtav1", {"g": "2", "crf": "30", "preset": "12"}),
}


def render_clip(seconds: float, fps: float, seed: int) -> list[np.ndarray]:
    robot = load_robot("so100")
    world = load_sim().sample_world(robot, np.random.default_rng(seed))
    names = robot.model.joint_names
    start = world.link_angles()
    frames = []
    with world:
        for i in range(int(seconds * fps)):
            t = i / fps
            world.command({n: float(a + 0.3 * np.sin(2 * np.pi * 0.4 * t + j)) for j, (n, a) in
                           enumerate(zip(names, start))})
            world.step(1 / fps)
            frames.append(world.render())
    return frames


def encode(path: Path, frames: list[np.ndarray], fps: float, codec: str, options: dict) -> None:
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its configuration to stderr otherwise
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=int(fps), options=options)
        context = stream.codec_context
        context.pix_fmt, (context.height, context.width) = "yuv420p", frames[0].shape[:2]
        for image in frames:
            container.mux(stream.encode(av.VideoFrame.from_ndarray(image, format="bgr24")))
        container.mux(stream.encode())


def timed(run, repeats: int) -> tuple[float, float]:
    """(wall s, process CPU s) of the fastest of `repeats` calls."""
    best = (np.inf, np.inf)
    for _ in range(repeats):
        wall, cpu = time.perf_counter(), time.process_time()
        run()
        best = min(best, (time.perf_counter() - wall, time.process_time() - cpu))
    return best


def decode_all(path: Path, thread_type: str, convert) -> int:
    count = 0
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = thread_type
        for frame in container.decode(stream):
            convert(frame)
            count += 1
    return count


def yuv_to_bgr(frame) -> np.ndarray:
    return cv2.cvtColor(frame.to_ndarray(), cv2.COLOR_YUV2BGR_I420)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--fps", type=float, default=30.0)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    print(f"rendering {args.seconds:g} s at {args.fps:g} fps ...", file=sys.stderr)
    frames = render_clip(args.seconds, args.fps, args.seed)
    n = len(frames)
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        for name, (codec, options) in ENCODINGS.items():
            path = Path(scratch) / f"{len(rows)}.mp4"
            print(f"encoding {name} ...", file=sys.stderr)
            encode(path, frames, args.fps, codec, options)
            size_mb = path.stat().st_size / 1e6
            for thread_type in THREAD_TYPES:
                print(f"  decoding with {thread_type} threads ...", file=sys.stderr)
                plain = timed(lambda: decode_all(path, thread_type, lambda f: None), args.repeats)
                bgr = timed(lambda: decode_all(path, thread_type, lambda f: f.to_ndarray(format="bgr24")),
                            args.repeats)
                via_cv2 = timed(lambda: decode_all(path, thread_type, yuv_to_bgr), args.repeats)
                rows.append((name, size_mb, thread_type, plain[0], bgr[0], via_cv2[0], bgr[1]))
            episode = VideoEpisode(path)
            recording = timed(lambda: sum(1 for _ in episode.frames()), args.repeats)[0]
            in_dataset = None
            if options.get("g") == "2":  # as LeRobot stores it: the episode's frames looked up by time
                entry = EpisodeEntry(0, n, Path(), path, 0.0)
                info = probe_video(path)
                dataset_episode = DatasetEpisode(entry, fps=info.fps, size=(info.width, info.height),
                                                 reading_names=None, video_key="", source=scratch)
                dataset_episode.table = lambda: (np.arange(n) / args.fps, None)
                in_dataset = timed(lambda: sum(1 for _ in dataset_episode.frames()), args.repeats)[0]
            rows.append((name, size_mb, "recording", recording, in_dataset))

    print(f"\n{n} frames of {frames[0].shape[1]}x{frames[0].shape[0]}, PyAV {av.__version__} "
          f"(FFmpeg {av.ffmpeg_version_info}), {os.cpu_count()} cores ({platform.processor() or platform.machine()}), "
          f"load average {os.getloadavg()[0]:.1f} at the end; ms per frame, fastest of {args.repeats}\n")
    print("| encoding | MB | threads | decode | + bgr24 | + cv2 | cpu |")
    print("|---|---:|---|---:|---:|---:|---:|")
    for name, size_mb, threads, *times in rows:
        if threads == "recording":
            video, dataset = times
            print(f"| {name} | {size_mb:.1f} | VideoEpisode | | {video / n * 1e3:.2f} | | |")
            if dataset is not None:
                print(f"| {name} | {size_mb:.1f} | DatasetEpisode | | {dataset / n * 1e3:.2f} | | |")
            continue
        plain, bgr, via_cv2, cpu = times
        print(f"| {name} | {size_mb:.1f} | {threads} | {plain / n * 1e3:.2f} | {bgr / n * 1e3:.2f} | "
              f"{via_cv2 / n * 1e3:.2f} | {cpu / n * 1e3:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

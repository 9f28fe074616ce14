"""One episode through `fidex smooth`: decoded, detected, tracked, solved, written.

Runs in whichever process the runner gives it (fidex.tools.smooth.runner): everything it needs
travels in an EpisodeJob (paths and small values), and what it returns is a small summary plus
the smoothed angles a dataset copy is made from. Decoding and detection run in a thread of their own
while the main thread tracks, so both cores work on one episode.
"""

from __future__ import annotations

import json
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from fidex_graph.vision.camera import load_camera_yaml
from fidex_graph.graph.config import TrackerConfig
from fidex_graph.solve.pipeline import FrameResult
from fidex_graph.recordings import RecordingError
from fidex_graph.model.objects import load_objects
from fidex_graph.model.robots import load_robot
from fidex_graph.solve.smoothing import EpisodeSmoother, SmoothingOptions
from fidex.tools.smooth import EPISODE_RRD, PER_EPISODE, outputs

LOOKAHEAD_FRAMES = 4  # decoded and detected frames waiting for the tracker at most


@dataclass(frozen=True)
class EpisodeJob:
    episode: object  # a fidex_graph.recordings.Episode (paths and small arrays: it pickles)
    robot: str
    camera: Path | None  # OpenCV YAML; None: the focal length is estimated over the episode
    out: Path  # the folder this episode's files go in
    causal: bool = False
    overlay: bool = False
    camera_motion: str = "static"
    lag_s: float = TrackerConfig.lag_s
    rerun: str | None = None  # FILE.rrd, a viewer's address, or PER_EPISODE: rerun.rrd in `out`; None: none
    objects: str = ""  # objects to locate too (names, comma-separated, or "all": fidex_graph.model.objects)


@dataclass(frozen=True)
class EpisodeOutcome:
    name: str
    index: int | None
    summary: dict
    motor_map: list | None  # per joint a fidex_graph.solve.motor_map.JointMap or None
    angles: np.ndarray  # (frames, joints) the smoothed angles (rad), URDF order: the dataset copy's source
    angle_sigmas: np.ndarray  # (frames, joints) rad
    reading_columns: list[int | None] | None  # per joint, its column in the episode's readings


def smooth_episode(job: EpisodeJob, progress: Callable[[int], None] = lambda done: None) -> EpisodeOutcome:
    """Smooth one episode and write its files; `progress(frames_done)` after each decoded frame."""
    started = time.perf_counter()
    robot = load_robot(job.robot)
    camera = load_camera_yaml(job.camera) if job.camera else None
    episode = job.episode
    options = SmoothingOptions(causal=job.causal, reading_units=episode.reading_units)
    tracking = TrackerConfig(camera_motion=job.camera_motion, lag_s=job.lag_s)
    objects = load_objects(job.objects, robot) if job.objects else ()
    smoother = EpisodeSmoother(robot, camera, episode.size, options, tracking=tracking, objects=objects)
    columns = reading_columns(episode, robot.model.joint_names)
    for frame, seen in _observed(episode, smoother):
        smoother.add(frame.image, frame.stamp, _in_joint_order(frame.readings, columns), seen)
        progress(frame.index + 1)
    smoothed = smoother.finish()
    job.out.mkdir(parents=True, exist_ok=True)
    results = [FrameResult(estimate, causal.markers_detected, causal.detect_ms, causal.total_ms, causal.guided_markers)
               for estimate, causal in zip(smoothed.estimates, smoothed.results)]
    outputs.write_states(job.out / "states.jsonl", robot.name, episode.name, smoothed.stamps, results)
    processing_s = time.perf_counter() - started
    summary = outputs.summary(robot, episode, smoothed, processing_s)
    (job.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    outputs.plot_joints(job.out / "joints.png", robot, episode, smoothed)
    if job.overlay or job.rerun is not None:
        rerun = str(job.out / EPISODE_RRD) if job.rerun == PER_EPISODE else job.rerun
        outputs.write_views(robot, episode, smoothed, camera, job.out / "overlay.mp4" if job.overlay else None, rerun,
                            objects)
    names = robot.model.joint_names
    angles = np.array([[e.joints.get(n, np.nan) for n in names] for e in smoothed.estimates], float)
    sigmas = np.array([[e.joint_sigmas.get(n, np.nan) for n in names] for e in smoothed.estimates], float)
    return EpisodeOutcome(episode.name, episode.index, summary, smoothed.motor_map, angles, sigmas, columns)


def reading_columns(episode, joint_names: tuple[str, ...]) -> list[int | None] | None:
    """Per joint, the column of the episode's readings that measures it (None: no column does).

    A reading named like the joint, with LeRobot's ".pos" suffix or an arm prefix ("main_"),
    is that joint's; unnamed readings (`observation.state[i]`) are taken in the URDF's order
    when there are as many as joints."""
    names = episode.reading_names
    if names is None:
        return None
    bare = [name.removesuffix(".pos") for name in names]
    columns = [next((i for i, b in enumerate(bare) if b == joint or b.endswith("_" + joint)), None)
               for joint in joint_names]
    if any(c is not None for c in columns):
        return columns
    if len(names) == len(joint_names):
        return list(range(len(names)))
    raise RecordingError(f"{episode.source}: its readings ({', '.join(names[:4])}{' ...' if len(names) > 4 else ''}) "
                         f"name none of the robot's joints ({', '.join(joint_names)})")


def _in_joint_order(readings: np.ndarray | None, columns: list[int | None] | None) -> np.ndarray | None:
    if readings is None or columns is None:
        return None
    return np.array([readings[c] if c is not None else np.nan for c in columns], float)


def _observed(episode, smoother: EpisodeSmoother):
    """(frame, its first-pass observations) in order, decoded and detected one thread ahead."""
    ahead: queue.Queue = queue.Queue(LOOKAHEAD_FRAMES)
    failure: list[BaseException] = []
    stop = threading.Event()

    def produce():
        try:
            for frame in episode.frames():
                if stop.is_set():
                    return
                ahead.put((frame, smoother.observe(frame.image)))
        except BaseException as err:  # handed to the consumer, which raises it in its own thread
            failure.append(err)
        finally:
            ahead.put(None)

    thread = threading.Thread(target=produce, name=f"decode {episode.name}", daemon=True)
    thread.start()
    try:
        while (item := ahead.get()) is not None:
            yield item
    finally:
        stop.set()
        while thread.is_alive():  # unblock a producer waiting on a full queue
            try:
                ahead.get_nowait()
            except queue.Empty:
                thread.join(0.05)
    if failure:
        raise failure[0]

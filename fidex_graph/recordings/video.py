"""Video files through PyAV (FFmpeg): H.264, AV1 and whatever else the wheel's FFmpeg decodes.

Frames come out one at a time in presentation order, converted to BGR only when kept. A frame's
time is its pts in the stream's time base. Decoding runs on FFmpeg's threads
(DECODE_THREAD_TYPE, chosen by scripts/measure_decode.py: docs/recordings.md).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import numpy as np

from fidex_graph.recordings.encoders import read_encoders, readings_array
from fidex_graph.recordings.episode import RADIANS, Episode, EpisodeFrame, RecordingError

VIDEO_SUFFIXES = (".mp4", ".mkv", ".mov", ".avi", ".webm", ".m4v")
DECODE_THREAD_TYPE = "AUTO"  # FFmpeg's frame and slice threads: see docs/recordings.md for the measurement


@dataclass(frozen=True)
class VideoInfo:
    width: int  # px
    height: int  # px
    fps: float  # the stream's average rate
    frame_count: int  # from the container's index, else counted by demuxing
    start_s: float  # pts of the stream's start, s (frame stamps count from here)


def reason(err: BaseException) -> str:
    """FFmpeg's own words for an error, without PyAV's errno and path decoration."""
    return getattr(err, "strerror", None) or " ".join(str(err).split()) or type(err).__name__


@contextlib.contextmanager
def open_video(path: Path, thread_type: str = DECODE_THREAD_TYPE):
    """(container, its first video stream), closed on exit; RecordingError if it is not a video."""
    try:
        container = av.open(str(path), "r")
    except (av.error.FFmpegError, OSError) as err:
        raise RecordingError(f"{path}: cannot open video ({reason(err)})") from None
    try:
        if not container.streams.video:
            raise RecordingError(f"{path}: no video stream")
        stream = container.streams.video[0]
        stream.codec_context.thread_type = thread_type  # (PyAV 19 deprecates the stream's own attributes)
        yield container, stream
    finally:
        container.close()


def probe_video(path: Path) -> VideoInfo:
    """Size, rate and frame count of the video at `path`, without decoding it."""
    with open_video(path) as (container, stream):
        frame_count = stream.frames or _count_packets(container, stream, path)
        rate = stream.average_rate or stream.guessed_rate or stream.base_rate
        if not rate and stream.duration and stream.time_base:
            rate = frame_count / float(stream.duration * stream.time_base)
        width, height = stream.codec_context.width, stream.codec_context.height
        if not rate or not width:
            raise RecordingError(f"{path}: the video stream gives no {'frame rate' if width else 'image size'}")
        start = stream.start_time * stream.time_base if stream.start_time is not None else 0
        return VideoInfo(width, height, float(rate), frame_count, float(start))


def _count_packets(container, stream, path: Path) -> int:
    """Frames in a container whose index does not say (MKV, AVI): its packets, demuxed not decoded."""
    try:
        return sum(1 for packet in container.demux(stream) if packet.size)
    except av.error.FFmpegError as err:
        raise RecordingError(f"{path}: cannot read video ({reason(err)})") from None


def to_bgr(frame: av.VideoFrame) -> np.ndarray:
    return frame.to_ndarray(format="bgr24")


class VideoEpisode(Episode):
    """A video file, each frame stamped by its pts from the stream's start; readings, if given, from
    an --encoders .jsonl file with one line per frame (rad)."""

    def __init__(self, path: Path, *, encoders: Path | None = None):
        self.path = Path(path)
        info = probe_video(self.path)
        if info.frame_count == 0:
            raise RecordingError(f"{self.path}: the video has no frames")
        self.name, self.index, self.source = self.path.stem, None, str(self.path)
        self.fps, self.frame_count, self.size = info.fps, info.frame_count, (info.width, info.height)
        self._start_s = info.start_s
        self._readings = None
        self.reading_names = self.reading_units = None
        if encoders is not None:
            self.reading_names, self._readings = readings_array(
                read_encoders(Path(encoders), self.frame_count, "frames"), Path(encoders))
            self.reading_units = RADIANS

    def readings(self) -> np.ndarray | None:
        return None if self._readings is None else self._readings.copy()

    def frames(self) -> Iterator[EpisodeFrame]:
        with open_video(self.path) as (container, stream):
            time_base = float(stream.time_base)
            index = 0
            try:
                for frame in container.decode(stream):
                    if index == self.frame_count:
                        raise RecordingError(f"{self.path}: holds more frames than the {self.frame_count} its "
                                             f"index lists")
                    stamp = index / self.fps if frame.pts is None else frame.pts * time_base - self._start_s
                    yield EpisodeFrame(index, stamp, to_bgr(frame),
                                       None if self._readings is None else self._readings[index].copy())
                    index += 1
            except av.error.FFmpegError as err:
                raise RecordingError(f"{self.path}: decoding failed after {index} of {self.frame_count} frames "
                                     f"({reason(err)})") from None
        if index < self.frame_count:
            raise RecordingError(f"{self.path}: the video ends after {index} of its {self.frame_count} frames "
                                 f"(truncated?)")


def frames_at(container, stream, times_s: np.ndarray, tolerance_s: float, path: Path,
              what: str) -> Iterator[tuple[int, np.ndarray]]:
    """(i, BGR image) for each wanted time times_s[i] (s, pts time, ascending): the frame whose pts lies
    within tolerance_s of it, found by one seek to the keyframe before the first time and decoding on.
    RecordingError naming `what` (e.g. "episode 3") and the frame reached when a time has no frame."""
    time_base = float(stream.time_base)
    container.seek(max(0, math.floor((times_s[0] - tolerance_s) / time_base)), stream=stream, backward=True)
    index, last_time, last_image = 0, -math.inf, None
    try:
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            time = frame.pts * time_base
            while index < len(times_s) and abs(times_s[index] - last_time) < tolerance_s:
                yield index, last_image.copy()  # a time repeated in the table: the frame already decoded
                index += 1
            if index == len(times_s):
                return
            if time < times_s[index] - tolerance_s:
                continue
            if time >= times_s[index] + tolerance_s:
                raise RecordingError(f"{path}: {what} frame {index}: no frame within {tolerance_s * 1e3:.1f} ms of "
                                     f"{times_s[index]:.4f} s (the nearest after it is at {time:.4f} s)")
            last_time, last_image = time, to_bgr(frame)
            yield index, last_image
            index += 1
    except av.error.FFmpegError as err:
        raise RecordingError(f"{path}: {what}: decoding failed at frame {index} of {len(times_s)} "
                             f"({reason(err)})") from None
    while index < len(times_s) and abs(times_s[index] - last_time) < tolerance_s:
        yield index, last_image.copy()
        index += 1
    if index < len(times_s):
        raise RecordingError(f"{path}: {what}: the video ends at frame {index} of {len(times_s)} "
                             f"(wanted {times_s[index]:.4f} s; truncated?)")

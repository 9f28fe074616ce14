"""What every recording becomes: episodes of stamped frames, each with its readings.

A video file, a folder of images and each episode of a LeRobotDataset are all an `Episode`:
its size, rate and frame count known before any frame is decoded, and `frames()` streaming
one decoded frame at a time so that memory stays flat however long the recording. An
Episode holds paths and small arrays only (no open file), so it can be sent to another
process and decoded there.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

# The units of Episode.reading_units
RADIANS = "rad"  # an --encoders file: fidex's convention, true angle = reading + offset
DATASET_UNITS = "dataset"  # observation.state as recorded: degrees, +-100 or percent (no dataset says which)


class RecordingError(ValueError):
    """A recording cannot be read as given; the message is one line naming the file."""


@dataclass(frozen=True)
class EpisodeFrame:
    index: int  # frame number within the episode, from 0
    stamp: float  # s from the episode's start (a dataset's `timestamp`, a video's pts)
    image: np.ndarray  # BGR uint8 (height, width, 3)
    readings: np.ndarray | None  # (n,) this frame's readings in Episode.reading_units, or None


class Episode(ABC):
    """One stretch of recording. Subclasses set the fields in __init__ and stream frames()."""

    name: str  # "episode_000003" for a dataset episode, else the file or folder stem
    index: int | None  # the dataset's episode_index; None for a video or images
    fps: float  # frames per second (nominal: stamps say when each frame was taken)
    frame_count: int
    size: tuple[int, int]  # width, height (px)
    reading_names: tuple[str, ...] | None  # what readings[i] measures; None without readings
    reading_units: str | None  # RADIANS, DATASET_UNITS, or None without readings
    source: str  # the file or folder the frames come from, for messages

    @abstractmethod
    def frames(self) -> Iterator[EpisodeFrame]:
        """Every frame in order, decoded one at a time. Raises RecordingError naming the file and
        the frame reached if the recording turns out broken part-way (truncated, unreadable)."""

    @abstractmethod
    def readings(self) -> np.ndarray | None:
        """(frame_count, n) float64 readings of every frame without decoding any image, or None."""

    def __repr__(self) -> str:
        return (f"{type(self).__name__}({self.name!r}, {self.frame_count} frames at {self.fps:g} fps, "
                f"{self.size[0]}x{self.size[1]}, from {self.source})")

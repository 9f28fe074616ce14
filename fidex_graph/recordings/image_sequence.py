"""A folder of images, or a glob pattern of them, as one episode: sorted by name (numbers inside
names compared as numbers, so frame_2 comes before frame_10), stamped index / fps."""

from __future__ import annotations

import glob
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from fidex_graph.vision.images import ImageError, read_image
from fidex_graph.recordings.encoders import read_encoders, readings_array
from fidex_graph.recordings.episode import RADIANS, Episode, EpisodeFrame, RecordingError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
DEFAULT_FPS = 30.0  # when the images do not say and the caller does not either


def natural_key(path: Path) -> list:
    """Sort key of a file name with its digit runs compared as numbers."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", path.name)]


def folder_images(folder: Path) -> list[Path]:
    images = sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                    key=natural_key)
    if not images:
        raise RecordingError(f"{folder}: no images in the folder ({', '.join(IMAGE_SUFFIXES)})")
    return images


def glob_images(pattern: str) -> list[Path]:
    images = sorted((Path(p) for p in glob.glob(pattern) if Path(p).is_file()), key=lambda p: (p.parent, natural_key(p)))
    if not images:
        raise RecordingError(f"{pattern}: the pattern matches no files")
    return images


class ImageSequenceEpisode(Episode):
    """Images in the given order, all of the first one's size; readings from an --encoders .jsonl file
    with one line per image (rad)."""

    def __init__(self, paths: list[Path], name: str, source: str, *, fps: float | None = None,
                 encoders: Path | None = None):
        if fps is not None and not (fps > 0 and np.isfinite(fps)):
            raise RecordingError(f"{source}: the frame rate must be a positive number of frames per second, not {fps}")
        self.paths = list(paths)
        self.name, self.index, self.source = name, None, source
        self.fps, self.frame_count = float(fps or DEFAULT_FPS), len(self.paths)
        height, width = self._read(0).shape[:2]
        self.size = (width, height)
        self._readings = None
        self.reading_names = self.reading_units = None
        if encoders is not None:
            self.reading_names, self._readings = readings_array(
                read_encoders(Path(encoders), self.frame_count, "images"), Path(encoders))
            self.reading_units = RADIANS

    def _read(self, index: int) -> np.ndarray:
        try:
            return read_image(self.paths[index])
        except ImageError as err:
            raise RecordingError(f"{err} (image {index} of {self.frame_count})") from None

    def readings(self) -> np.ndarray | None:
        return None if self._readings is None else self._readings.copy()

    def frames(self) -> Iterator[EpisodeFrame]:
        for index in range(self.frame_count):
            image = self._read(index)
            if image.shape[1::-1] != self.size:
                raise RecordingError(f"{self.paths[index]}: {image.shape[1]}x{image.shape[0]} px, but the first image "
                                     f"({self.paths[0].name}) is {self.size[0]}x{self.size[1]}")
            yield EpisodeFrame(index, index / self.fps, image,
                               None if self._readings is None else self._readings[index].copy())

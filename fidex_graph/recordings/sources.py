"""open_recording: whatever the user named (a video, images, a LeRobotDataset) as a list of Episodes."""

from __future__ import annotations

import glob
from pathlib import Path

from fidex_graph.recordings.episode import Episode, RecordingError
from fidex_graph.recordings.image_sequence import IMAGE_SUFFIXES, ImageSequenceEpisode, folder_images, glob_images
from fidex_graph.recordings.lerobot_dataset import INFO_PATH, is_dataset, open_dataset
from fidex_graph.recordings.video import VideoEpisode


def open_recording(input: str, *, encoders: Path | None = None, video_key: str | None = None,
                   episodes: str | None = None, fps: float | None = None) -> list[Episode]:
    """The episodes of `input`:
    - a LeRobotDataset root (a folder with meta/info.json): one Episode per chosen episode (`episodes`
      like "0,3-5", default all), frames from camera `video_key` (default the first stored as video),
      readings from observation.state in the dataset's units;
    - a video file: one Episode, stamps from its pts;
    - a folder of images or a glob pattern ("frames/*.png"): one Episode, stamps index / `fps` (default 30).
    `encoders` (a .jsonl file, one {joint: rad} line per frame) gives a video or images their readings.
    Every problem with the input is a RecordingError with a one-line message naming the file.
    """
    path = Path(input)
    if path.is_dir() and is_dataset(path):
        _only_for_images_and_video(input, encoders=encoders, fps=fps)
        return list(open_dataset(path, video_key=video_key, episodes=episodes))
    for option, value in (("a video key", video_key), ("an episodes selection", episodes)):
        if value is not None:
            raise RecordingError(f"{input}: {option} applies to a LeRobotDataset only (a folder with {INFO_PATH})")
    encoders = Path(encoders) if encoders is not None else None
    if path.is_dir():
        if (path / "meta").is_dir():
            raise RecordingError(f"{path}: has meta/ but no {INFO_PATH}: not a LeRobotDataset, and not images")
        return [ImageSequenceEpisode(folder_images(path), path.name, str(path), fps=fps, encoders=encoders)]
    if path.is_file():
        if path.suffix.lower() in IMAGE_SUFFIXES:
            return [ImageSequenceEpisode([path], path.stem, str(path), fps=fps, encoders=encoders)]
        if fps is not None:
            raise RecordingError(f"{path}: a frame rate applies to images only: a video's frame times come "
                                 f"from the file")
        return [VideoEpisode(path, encoders=encoders)]
    if glob.has_magic(input):
        images = glob_images(input)
        return [ImageSequenceEpisode(images, Path(input).parent.name or images[0].resolve().parent.name, input, fps=fps,
                                     encoders=encoders)]
    raise RecordingError(f"{input}: no such file or folder")


def _only_for_images_and_video(input: str, **options) -> None:
    for option, value in options.items():
        if value is not None:
            raise RecordingError(f"{input}: {option} applies to a video or images; a LeRobotDataset has its own "
                                 f"({'observation.state' if option == 'encoders' else 'fps in meta/info.json'})")

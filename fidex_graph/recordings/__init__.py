"""Recordings in, per-frame columns out: videos, image folders and LeRobotDatasets read as episodes
of stamped frames (open_recording), and a dataset written back with added columns
(write_dataset_copy). Formats and timing rules: docs/recordings.md."""

from fidex_graph.recordings.encoders import read_encoders
from fidex_graph.recordings.episode import DATASET_UNITS, RADIANS, Episode, EpisodeFrame, RecordingError
from fidex_graph.recordings.lerobot_write import write_dataset_copy
from fidex_graph.recordings.sources import open_recording

__all__ = ["DATASET_UNITS", "RADIANS", "Episode", "EpisodeFrame", "RecordingError", "open_recording",
           "read_encoders", "write_dataset_copy"]

"""Recordings in, per-frame columns out: videos, image folders and LeRobotDatasets read as episodes
of stamped frames (open_recording), and a dataset written back with added columns
(write_dataset_copy). Formats and timing rules: docs/recordings.md.

Beside the data flow: the solves take frames already read, so only the tools and scripts import
this (`fidex estimate`, `calibrate`, `smooth`); it imports PyAV, pyarrow and vision's image reader.

The names below load their modules on first use (PEP 562), so that commands needing only the
encoder-file reader (`fidex estimate`, `fidex calibrate`) do not pay for importing PyAV and pyarrow.
"""

from importlib import import_module

_HOMES = {
    "DATASET_UNITS": "episode", "RADIANS": "episode", "Episode": "episode", "EpisodeFrame": "episode",
    "RecordingError": "episode", "read_encoders": "encoders", "open_recording": "sources",
    "write_dataset_copy": "lerobot_write",
}
__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(import_module(f"{__name__}.{_HOMES[name]}"), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__

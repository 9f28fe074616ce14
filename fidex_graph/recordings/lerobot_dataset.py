"""LeRobotDataset folders (format v3.0, and v2.1) read with pyarrow and PyAV, without LeRobot or torch.

v3.0 (LeRobot 0.4+): `meta/info.json` (fps, features, path templates), `meta/episodes/chunk-*/file-*.parquet`
(one row per episode: `length`, `data/chunk_index|file_index`, `videos/<key>/chunk_index|file_index|
from_timestamp`), `data/chunk-*/file-*.parquet` (one row per frame, many episodes per file:
`episode_index`, `frame_index`, `timestamp` restarting at 0 per episode, `observation.state`),
`videos/<key>/chunk-*/file-*.mp4` with episodes concatenated: a frame's time in the MP4 is its
episode's from_timestamp + its timestamp. v2.1: one parquet and one MP4 per episode,
`meta/episodes.jsonl`, and a frame's time in its MP4 is its timestamp.

Each frame is the one whose pts lies within half a frame period of that time (LeRobot itself
asks for 1e-4 s, which holds for the files it writes; half a period still picks the one right
frame of a constant-rate stream and tolerates re-muxed files).
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fidex_graph.recordings.episode import DATASET_UNITS, Episode, EpisodeFrame, RecordingError
from fidex_graph.recordings.video import frames_at, open_video

INFO_PATH = "meta/info.json"
EPISODES_DIR = "meta/episodes"  # v3.0
LEGACY_EPISODES_PATH = "meta/episodes.jsonl"  # v2.1
STATE_KEY = "observation.state"
SUPPORTED_VERSIONS = ("v3.0", "v2.1", "v2.0")


def is_dataset(path: Path) -> bool:
    return (Path(path) / INFO_PATH).is_file()


def read_info(root: Path) -> dict:
    """meta/info.json with the fields this module relies on checked; RecordingError naming the file."""
    path = Path(root) / INFO_PATH
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read {path}: {getattr(err, 'strerror', None) or err}") from None
    except (json.JSONDecodeError, RecursionError) as err:
        raise RecordingError(f"{path}: not valid JSON ({getattr(err, 'msg', err)})") from None
    if not isinstance(info, dict):
        raise RecordingError(f"{path}: not a JSON object")
    missing = [key for key in ("codebase_version", "fps", "features", "data_path") if key not in info]
    if missing:
        raise RecordingError(f"{path}: no {', '.join(missing)} (not a LeRobotDataset's info.json?)")
    if info["codebase_version"] not in SUPPORTED_VERSIONS:
        raise RecordingError(f"{path}: LeRobotDataset format {info['codebase_version']} is not supported "
                             f"({', '.join(SUPPORTED_VERSIONS)} are)")
    if not isinstance(info["features"], dict) or not (isinstance(info["fps"], (int, float)) and info["fps"] > 0):
        raise RecordingError(f"{path}: features must be an object and fps a positive number")
    return info


def is_v3(info: dict) -> bool:
    return info["codebase_version"].startswith("v3")


def video_keys(info: dict) -> list[str]:
    """The dataset's cameras stored as video, in info.json's order."""
    return [key for key, feature in info["features"].items() if isinstance(feature, dict) and
            feature.get("dtype") == "video"]


def state_names(info: dict) -> tuple[str, ...] | None:
    """observation.state's names ("shoulder_pan.pos", ...), None if the dataset has no such feature."""
    feature = info["features"].get(STATE_KEY)
    if not isinstance(feature, dict):
        return None
    size = int(np.prod(feature.get("shape", [0])))
    names = feature.get("names")
    if isinstance(names, dict) and len(names) == 1:  # v2.0's {"motors": [...]}
        names = next(iter(names.values()))
    if isinstance(names, list) and len(names) == size and all(isinstance(n, str) for n in names):
        return tuple(names)
    return tuple(f"{STATE_KEY}[{i}]" for i in range(size))


def frame_size(info: dict, key: str) -> tuple[int, int]:
    """(width, height) of a camera feature, from its video info or its shape and dimension names."""
    feature = info["features"][key]
    video = feature.get("info") or feature.get("video_info") or {}
    if "video.width" in video and "video.height" in video:
        return int(video["video.width"]), int(video["video.height"])
    shape, names = list(feature.get("shape", [])), feature.get("names")
    if isinstance(names, list) and "height" in names and "width" in names and len(names) == len(shape):
        return int(shape[names.index("width")]), int(shape[names.index("height")])
    return int(shape[1]), int(shape[0])  # LeRobot's (height, width, channels)


def parse_episodes(spec: str) -> list[int]:
    """"0,3-5" -> [0, 3, 4, 5]: sorted, each index once."""
    chosen: set[int] = set()
    for part in spec.split(","):
        match = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part)
        if not match or (match[2] is not None and int(match[2]) < int(match[1])):
            raise RecordingError(f"episodes {spec!r}: give indices and ranges like 0,3-5")
        first = int(match[1])
        chosen.update(range(first, int(match[2] or first) + 1))
    return sorted(chosen)


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5] -> "0-2, 5"."""
    runs: list[list[int]] = []
    for i in indices:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs)


@dataclass(frozen=True)
class EpisodeEntry:
    """Where one episode lies in the dataset."""
    index: int  # episode_index
    length: int  # frames
    data_file: Path  # the parquet holding its rows
    video_file: Path | None  # the MP4 holding its frames of the chosen camera (None: no camera asked for)
    from_timestamp: float  # s, where the episode starts in video_file (0 in v2.1)


def episode_entries(root: Path, info: dict, video_key: str | None) -> dict[int, EpisodeEntry]:
    """Every episode's entry, by episode_index; video files those of camera `video_key`."""
    return _v3_entries(root, info, video_key) if is_v3(info) else _v2_entries(root, info, video_key)


def _v3_entries(root: Path, info: dict, key: str | None) -> dict[int, EpisodeEntry]:
    files = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not files:
        raise RecordingError(f"{root / EPISODES_DIR}: no episodes metadata (chunk-*/file-*.parquet)")
    video = [f"videos/{key}/chunk_index", f"videos/{key}/file_index", f"videos/{key}/from_timestamp"] if key else []
    columns = ["episode_index", "length", "data/chunk_index", "data/file_index", *video]
    entries = {}
    for path in files:
        rows = read_parquet(path, columns, "the episodes metadata" + (f" of camera {key}" if key else "")).to_pydict()
        for row in zip(*(rows[c] for c in columns)):
            index, length, data_chunk, data_file = (int(v) for v in row[:4])
            video_file = None if not key else root / info["video_path"].format(
                video_key=key, chunk_index=row[4], file_index=row[5])
            entries[index] = EpisodeEntry(
                index, length, root / info["data_path"].format(chunk_index=data_chunk, file_index=data_file),
                video_file, float(row[6]) if key else 0.0)
    return entries


def _v2_entries(root: Path, info: dict, key: str | None) -> dict[int, EpisodeEntry]:
    path = root / LEGACY_EPISODES_PATH
    chunk_size = int(info.get("chunks_size", 1000))
    entries = {}
    for number, row in enumerate(read_jsonl(path), 1):
        try:
            index, length = int(row["episode_index"]), int(row["length"])
        except (KeyError, TypeError, ValueError):
            raise RecordingError(f"{path} line {number}: not an object with episode_index and length") from None
        chunk = index // chunk_size
        video_file = None if not key else root / info["video_path"].format(
            episode_chunk=chunk, video_key=key, episode_index=index)
        entries[index] = EpisodeEntry(
            index, length, root / info["data_path"].format(episode_chunk=chunk, episode_index=index), video_file, 0.0)
    return entries


def read_jsonl(path: Path) -> list:
    """The objects of a JSON Lines file (blank lines skipped); RecordingError naming the file and line."""
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read {path}: {getattr(err, 'strerror', None) or err}") from None
    rows = []
    for number, line in enumerate(lines, 1):
        if line.strip():
            try:
                rows.append(json.loads(line))
            except (json.JSONDecodeError, RecursionError):
                raise RecordingError(f"{path} line {number}: not valid JSON") from None
    return rows


def read_parquet(path: Path, columns: list[str], what: str, filters=None) -> pa.Table:
    try:
        schema = pq.read_schema(path)
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise RecordingError(f"{path}: no column {', '.join(missing)} ({what})")
        return pq.read_table(path, columns=columns, filters=filters)
    except (OSError, pa.ArrowException) as err:
        raise RecordingError(f"{path}: cannot read {what} ({' '.join(str(err).split())})") from None


class DatasetEpisode(Episode):
    """One episode of a LeRobotDataset, one camera's frames with observation.state's readings."""

    def __init__(self, entry: EpisodeEntry, *, fps: float, size: tuple[int, int], reading_names: tuple[str, ...] | None,
                 video_key: str, source: str):
        self.entry, self.video_key = entry, video_key
        self.name, self.index, self.source = f"episode_{entry.index:06d}", entry.index, source
        self.fps, self.frame_count, self.size = float(fps), entry.length, size
        self.reading_names = reading_names
        self.reading_units = DATASET_UNITS if reading_names is not None else None

    def table(self) -> tuple[np.ndarray, np.ndarray | None]:
        """(timestamps (frames,) s, readings (frames, n) or None) of the episode's rows, in frame order."""
        entry = self.entry
        columns = ["episode_index", "frame_index", "timestamp"] + ([STATE_KEY] if self.reading_names else [])
        table = read_parquet(entry.data_file, columns, f"episode {entry.index}'s frames",
                              filters=[("episode_index", "=", entry.index)])
        if table.num_rows != entry.length:
            raise RecordingError(f"{entry.data_file}: episode {entry.index} has {table.num_rows} rows; the "
                                 f"episodes metadata says {entry.length}")
        order = np.argsort(table.column("frame_index").to_numpy(), kind="stable")
        stamps = table.column("timestamp").to_numpy().astype(float)[order]
        if self.reading_names is None:
            return stamps, None
        values = table.column(STATE_KEY).combine_chunks()
        flat = np.asarray(values.flatten(), dtype=float)
        if len(flat) != entry.length * len(self.reading_names) or values.null_count:
            raise RecordingError(f"{entry.data_file}: episode {entry.index}'s {STATE_KEY} rows are not all "
                                 f"{len(self.reading_names)} numbers")
        return stamps, flat.reshape(entry.length, -1)[order]

    def readings(self) -> np.ndarray | None:
        return self.table()[1]

    def frames(self) -> Iterator[EpisodeFrame]:
        stamps, readings = self.table()
        what = f"episode {self.index}"
        with open_video(self.entry.video_file) as (container, stream):
            for i, image in frames_at(container, stream, self.entry.from_timestamp + stamps, 0.5 / self.fps,
                                      self.entry.video_file, what):
                if image.shape[1::-1] != self.size:
                    raise RecordingError(f"{self.entry.video_file}: {what}: frames are {image.shape[1]}x"
                                         f"{image.shape[0]} px; info.json says {self.size[0]}x{self.size[1]}")
                yield EpisodeFrame(i, float(stamps[i]), image, None if readings is None else readings[i].copy())


def open_dataset(root: Path, *, video_key: str | None = None, episodes: str | None = None) -> list[DatasetEpisode]:
    """The chosen episodes (all by default; "0,3-5") of the dataset at `root`, seen by `video_key`
    (default: its first camera stored as video)."""
    root = Path(root)
    info = read_info(root)
    cameras = video_keys(info)
    if video_key is None:
        if not cameras:
            images = [k for k, f in info["features"].items() if isinstance(f, dict) and f.get("dtype") == "image"]
            raise RecordingError(f"{root}: no camera stored as video" +
                                 (f" (cameras stored as images, not read here: {', '.join(images)})" if images else ""))
        video_key = cameras[0]
    elif video_key not in cameras:
        raise RecordingError(f"{root}: no video key {video_key!r}; its cameras are {', '.join(cameras) or 'none'}")
    if is_v3(info) and not info.get("video_path"):
        raise RecordingError(f"{root / INFO_PATH}: no video_path")
    entries = episode_entries(root, info, video_key)
    available = sorted(entries)
    if not available:
        raise RecordingError(f"{root}: the dataset has no episodes")
    chosen = available if episodes is None else parse_episodes(episodes)
    outside = [i for i in chosen if i not in entries]
    if outside:
        raise RecordingError(f"{root}: no episode {_ranges(outside)}; it has episodes {_ranges(available)}")
    size, names = frame_size(info, video_key), state_names(info)
    return [DatasetEpisode(entries[i], fps=info["fps"], size=size, reading_names=names, video_key=video_key,
                           source=str(root)) for i in chosen]

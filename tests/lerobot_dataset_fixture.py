"""Recordings made by the tests: videos encoded with PyAV, and LeRobotDataset folders written with
pyarrow in LeRobot's own layout (v3.0 as LeRobot 0.4 writes it, and v2.1), from given BGR frames
and observation.state rows.

The v3.0 layout follows LeRobot's recorder: each episode is encoded to its own MP4 (LeRobot's
options: GOP 2, CRF 30, yuv420p; SVT-AV1 at preset 12), then the episodes are joined into one MP4
per camera by stream copy through FFmpeg's concat demuxer, with the index at the front
(faststart); an episode's `from_timestamp` is the summed durations of the episodes before it.

numbered_frame / frame_number draw and read back a frame's number as a row of black and white
blocks, so a test can tell which frame a decoder returned, within codec loss.
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
STATE_NAMES = tuple(f"{joint}.pos" for joint in JOINTS)
VIDEO_KEY = "observation.images.front"
TASK = "Move the marked arm around."
CODEC_OPTIONS = {"libx264": {"g": "2", "crf": "30"},
                 "libsvtav1": {"g": "2", "crf": "30", "preset": "12"}}

NUMBER_BITS = 12  # frames 0..4095
BLOCK_PX = 16

# LeRobot's units for a simulated arm's readings (lerobot_readings): degrees around a mid-range
# zero, not the URDF's, two servos counting against the URDF's axis, the gripper in percent.
COUNTING_BACKWARDS = ("shoulder_lift", "wrist_flex")
MID_RANGE_DEG = np.array([2.5, -7.0, 4.0, -3.0, 11.0])
GRIPPER_RANGE_RAD = (-0.17, 1.75)  # what LeRobot's 0 and 100 percent stand for, in the tests' arm


# ------------------------------------------------------------------ LeRobot's units

def lerobot_readings(readings_rad: np.ndarray, names: Sequence[str] = JOINTS) -> np.ndarray:
    """Readings (T, n) in rad, fidex's convention, as LeRobot 0.4.4 records them (the gripper last)."""
    out = np.empty_like(readings_rad)
    for j, name in enumerate(names[:-1]):
        sign = -1.0 if name in COUNTING_BACKWARDS else 1.0
        out[:, j] = sign * np.degrees(readings_rad[:, j]) + MID_RANGE_DEG[j]
    low, high = GRIPPER_RANGE_RAD
    out[:, -1] = (readings_rad[:, -1] - low) / (high - low) * 100.0
    return out


def true_motor_map(offsets: np.ndarray, names: Sequence[str] = JOINTS) -> tuple[np.ndarray, np.ndarray]:
    """(scale, offset) per joint of URDF angle = scale * reading + offset, for lerobot_readings of
    readings whose true angle is reading + `offsets`."""
    scales, intercepts = np.empty(len(names)), np.empty(len(names))
    for j, name in enumerate(names[:-1]):
        sign = -1.0 if name in COUNTING_BACKWARDS else 1.0
        scales[j] = sign * np.pi / 180
        intercepts[j] = offsets[j] - scales[j] * MID_RANGE_DEG[j]
    low, high = GRIPPER_RANGE_RAD
    scales[-1] = (high - low) / 100.0
    intercepts[-1] = low + offsets[-1]
    return scales, intercepts


# ------------------------------------------------------------------ numbered frames

def numbered_frame(number: int, width: int = 256, height: int = 144) -> np.ndarray:
    """A BGR uint8 image showing `number` in binary: NUMBER_BITS blocks along the top, white = 1,
    over a colour gradient that changes with the number (so consecutive frames differ everywhere)."""
    y, x = np.mgrid[0:height, 0:width]
    image = np.stack([(x * 255 // width + 7 * number) % 256, (y * 255 // height) * np.ones_like(x),
                      np.full_like(x, (40 * number) % 200 + 30)], axis=-1).astype(np.uint8)
    for bit in range(NUMBER_BITS):
        value = 255 if (number >> bit) & 1 else 0
        image[4:4 + BLOCK_PX, 4 + bit * BLOCK_PX:4 + (bit + 1) * BLOCK_PX] = value
    return image


def frame_number(image: np.ndarray) -> int:
    """The number numbered_frame drew into `image` (read from each block's middle)."""
    number = 0
    for bit in range(NUMBER_BITS):
        block = image[8:BLOCK_PX, 8 + bit * BLOCK_PX:(bit + 1) * BLOCK_PX]
        number |= int(block.mean() > 127) << bit
    return number


# ------------------------------------------------------------------ video

def encode_video(path: Path, frames: Iterable[np.ndarray], fps: int, codec: str = "libx264",
                 options: dict[str, str] | None = None) -> int:
    """Encode BGR frames into `path` (yuv420p; CODEC_OPTIONS[codec] unless `options`); the frame count."""
    path.parent.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr otherwise
    count = 0
    with av.open(str(path), "w") as container:
        stream = container.add_stream(codec, rate=fps, options=CODEC_OPTIONS.get(codec, {}) if options is None
                                      else options)
        stream.codec_context.pix_fmt = "yuv420p"
        for image in frames:
            if count == 0:
                stream.codec_context.height, stream.codec_context.width = image.shape[:2]
            container.mux(stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="bgr24")))
            count += 1
        container.mux(stream.encode())
    return count


def video_duration_s(path: Path) -> float:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return float(stream.duration * stream.time_base)


def concatenate_videos(parts: Sequence[Path], out: Path) -> None:
    """The parts one after another in `out`, packets copied (no re-encoding), index at the front."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as scratch:
        listing = Path(scratch) / "parts.ffconcat"
        listing.write_text("ffconcat version 1.0\n" + "".join(f"file '{p.resolve()}'\n" for p in parts))
        with av.open(str(listing), "r", format="concat", options={"safe": "0"}) as source, \
                av.open(str(out), "w", format="mp4", options={"movflags": "faststart"}) as target:
            inp = source.streams.video[0]
            stream = target.add_stream_from_template(inp, opaque=True)
            stream.time_base = inp.time_base
            for packet in source.demux(inp):
                if packet.dts is None:
                    continue
                packet.stream = stream
                target.mux(packet)


def video_info(path: Path) -> dict:
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        context = stream.codec_context
        return {"video.height": context.height, "video.width": context.width, "video.codec": context.codec.canonical_name,
                "video.pix_fmt": context.pix_fmt, "video.is_depth_map": False, "video.fps": round(float(stream.base_rate)),
                "video.channels": 3, "has_audio": False}


# ------------------------------------------------------------------ tables and stats

def _vectors(rows: np.ndarray) -> pa.Array:
    rows = np.asarray(rows, np.float32)
    return pa.FixedSizeListArray.from_arrays(pa.array(rows.reshape(-1), pa.float32()), rows.shape[1])


def feature_stats(values: np.ndarray) -> dict[str, list]:
    """LeRobot's per-feature statistics of (frames, n) values: min, max, mean, std, count, quantiles."""
    values = np.asarray(values, float).reshape(len(values), -1)
    stats = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
             "count": np.array([len(values)])}
    for q in (1, 10, 50, 90, 99):
        stats[f"q{q:02d}"] = np.quantile(values, q / 100, axis=0)
    return {k: v.tolist() for k, v in stats.items()}


def image_stats(frames: Sequence[np.ndarray]) -> dict[str, list]:
    """Per-channel RGB statistics in [0, 1], shaped (3, 1, 1) as LeRobot keeps them for cameras."""
    pixels = np.concatenate([f[..., ::-1].reshape(-1, 3) for f in frames[::max(1, len(frames) // 10)]]) / 255.0
    stats = {k: [[[c]] for c in v] for k, v in feature_stats(pixels).items() if k != "count"}
    return {**stats, "count": [len(frames)]}


def _tasks_table(tasks: list[str]) -> pa.Table:
    """meta/tasks.parquet as pandas writes a DataFrame indexed by task (LeRobot reads it with pandas)."""
    pandas_meta = {"index_columns": ["__index_level_0__"],
                   "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                       "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    return table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})


def _features(height: int, width: int, video_key: str, video: dict) -> dict:
    vector = {"dtype": "float32", "shape": [len(STATE_NAMES)], "names": list(STATE_NAMES)}
    scalar = {"shape": [1], "names": None}
    return {"action": dict(vector), "observation.state": dict(vector),
            video_key: {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"],
                        "info": video},
            "timestamp": {"dtype": "float32", **scalar}, "frame_index": {"dtype": "int64", **scalar},
            "episode_index": {"dtype": "int64", **scalar}, "index": {"dtype": "int64", **scalar},
            "task_index": {"dtype": "int64", **scalar}}


def _frame_rows(states: list[np.ndarray], fps: int, first_episode: int = 0) -> dict[str, np.ndarray]:
    lengths = [len(s) for s in states]
    return {"observation.state": np.concatenate(states), "action": np.concatenate(states),
            "timestamp": np.concatenate([np.arange(n) / fps for n in lengths]).astype(np.float32),
            "frame_index": np.concatenate([np.arange(n) for n in lengths]),
            "episode_index": np.concatenate([np.full(n, first_episode + e) for e, n in enumerate(lengths)]),
            "index": np.arange(sum(lengths)), "task_index": np.zeros(sum(lengths), np.int64)}


def _data_table(rows: dict[str, np.ndarray]) -> pa.Table:
    return pa.table({key: _vectors(v) if v.ndim == 2 else pa.array(v) for key, v in rows.items()})


def _episode_stats(rows: dict[str, np.ndarray], frames: Sequence[np.ndarray], video_key: str) -> dict:
    stats = {key: feature_stats(v) for key, v in rows.items()}
    stats[video_key] = image_stats(frames)
    return stats


def _merged_stats(per_episode: list[dict]) -> dict:
    """Dataset stats from episode stats, as LeRobot aggregates them (count-weighted)."""
    merged = {}
    for key in per_episode[0]:
        parts = [s[key] for s in per_episode]
        counts = np.array([p["count"][0] for p in parts], float)
        weights = counts / counts.sum()
        mean = sum(w * np.array(p["mean"]) for w, p in zip(weights, parts))
        var = sum(w * (np.array(p["std"]) ** 2 + (np.array(p["mean"]) - mean) ** 2) for w, p in zip(weights, parts))
        merged[key] = {"min": np.min([p["min"] for p in parts], 0).tolist(),
                       "max": np.max([p["max"] for p in parts], 0).tolist(),
                       "mean": mean.tolist(), "std": np.sqrt(var).tolist(), "count": [int(counts.sum())]}
        for q in (k for k in parts[0] if k.startswith("q")):
            merged[key][q] = sum(w * np.array(p[q]) for w, p in zip(weights, parts)).tolist()
    return merged


def _write_json(path: Path, data) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4))


# ------------------------------------------------------------------ datasets

def write_lerobot_dataset(root: Path, episodes: Sequence[tuple[Sequence[np.ndarray], np.ndarray]], *, fps: int = 30,
                          codec: str = "libx264", codec_options: dict[str, str] | None = None,
                          video_key: str = VIDEO_KEY, version: str = "v3.0", robot_type: str = "so100_follower") -> Path:
    """A LeRobotDataset at `root` (created) from (BGR frames, observation.state (frames, 6) float32) per
    episode, episode indices from 0; `action` repeats the state; one task. version "v3.0" or "v2.1";
    the video encoded with `codec` and LeRobot's options for it unless `codec_options` are given."""
    root = Path(root)
    episodes = [(list(frames), np.asarray(states, np.float32)) for frames, states in episodes]
    for e, (frames, states) in enumerate(episodes):
        if len(frames) != len(states) or states.shape[1:] != (len(STATE_NAMES),):
            raise ValueError(f"episode {e}: {len(frames)} frames and states of shape {states.shape}")
    height, width = episodes[0][0][0].shape[:2]
    root.mkdir(parents=True)
    (root / "README.md").write_text("# A test dataset\n\nWritten by tests/lerobot_dataset_fixture.py in LeRobot's layout.\n")
    if version == "v3.0":
        return _write_v30(root, episodes, fps, (codec, codec_options), video_key, robot_type, height, width)
    if version == "v2.1":
        return _write_v21(root, episodes, fps, (codec, codec_options), video_key, robot_type, height, width)
    raise ValueError(f"version {version!r}: v3.0 or v2.1")


def _info(version: str, robot_type: str, episodes: list, fps: int, features: dict, **paths) -> dict:
    return {"codebase_version": version, "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": sum(len(s) for _, s in episodes), "total_tasks": 1, "chunks_size": 1000,
            **paths, "fps": fps, "splits": {"train": f"0:{len(episodes)}"}, "features": features}


def _write_v30(root, episodes, fps, encoding, video_key, robot_type, height, width) -> Path:
    video_path = root / "videos" / video_key / "chunk-000" / "file-000.mp4"
    with tempfile.TemporaryDirectory() as scratch:
        parts = [Path(scratch) / f"episode_{e:06d}.mp4" for e in range(len(episodes))]
        for part, (frames, _) in zip(parts, episodes):
            encode_video(part, frames, fps, *encoding)
        durations = [video_duration_s(p) for p in parts]
        concatenate_videos(parts, video_path)
    starts = np.concatenate([[0.0], np.cumsum(durations)])
    rows = _frame_rows([s for _, s in episodes], fps)
    data_path = root / "data" / "chunk-000" / "file-000.parquet"
    data_path.parent.mkdir(parents=True)
    pq.write_table(_data_table(rows), data_path)

    ends = np.cumsum([len(s) for _, s in episodes])
    per_episode = []
    for e, (frames, _) in enumerate(episodes):
        mine = rows["episode_index"] == e
        per_episode.append(_episode_stats({k: v[mine] for k, v in rows.items()}, frames, video_key))
    meta = {"episode_index": list(range(len(episodes))), "tasks": [[TASK]] * len(episodes),
            "length": [len(s) for _, s in episodes], "data/chunk_index": [0] * len(episodes),
            "data/file_index": [0] * len(episodes),
            "dataset_from_index": [int(n) for n in np.concatenate([[0], ends[:-1]])],
            "dataset_to_index": [int(n) for n in ends],
            f"videos/{video_key}/chunk_index": [0] * len(episodes), f"videos/{video_key}/file_index": [0] * len(episodes),
            f"videos/{video_key}/from_timestamp": starts[:-1].tolist(),
            f"videos/{video_key}/to_timestamp": starts[1:].tolist(),
            "meta/episodes/chunk_index": [0] * len(episodes), "meta/episodes/file_index": [0] * len(episodes)}
    for key in per_episode[0]:
        for stat in per_episode[0][key]:
            meta[f"stats/{key}/{stat}"] = [s[key][stat] for s in per_episode]
    episodes_path = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    episodes_path.parent.mkdir(parents=True)
    pq.write_table(pa.table(meta), episodes_path)
    pq.write_table(_tasks_table([TASK]), root / "meta" / "tasks.parquet")
    _write_json(root / "meta" / "stats.json", _merged_stats(per_episode))
    features = _features(height, width, video_key, video_info(video_path))
    _write_json(root / "meta" / "info.json", _info(
        "v3.0", robot_type, episodes, fps, features, data_files_size_in_mb=100, video_files_size_in_mb=200,
        data_path="data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        video_path="videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"))
    return root


def _write_v21(root, episodes, fps, encoding, video_key, robot_type, height, width) -> Path:
    first = 0
    episode_lines, stats_lines = [], []
    for e, (frames, states) in enumerate(episodes):
        video = root / "videos" / "chunk-000" / video_key / f"episode_{e:06d}.mp4"
        encode_video(video, frames, fps, *encoding)
        rows = _frame_rows([states], fps, first_episode=e)
        rows["index"] += first
        first += len(states)
        data = root / "data" / "chunk-000" / f"episode_{e:06d}.parquet"
        data.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(_data_table(rows), data)
        episode_lines.append({"episode_index": e, "tasks": [TASK], "length": len(states)})
        stats_lines.append({"episode_index": e, "stats": _episode_stats(rows, frames, video_key)})
    meta = root / "meta"
    meta.mkdir(parents=True)
    (meta / "episodes.jsonl").write_text("".join(json.dumps(line) + "\n" for line in episode_lines))
    (meta / "episodes_stats.jsonl").write_text("".join(json.dumps(line) + "\n" for line in stats_lines))
    (meta / "tasks.jsonl").write_text(json.dumps({"task_index": 0, "task": TASK}) + "\n")
    features = _features(height, width, video_key, video_info(root / "videos" / "chunk-000" / video_key /
                                                                "episode_000000.mp4"))
    _write_json(meta / "info.json", _info(
        "v2.1", robot_type, episodes, fps, features, total_chunks=1, total_videos=len(episodes),
        data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"))
    return root

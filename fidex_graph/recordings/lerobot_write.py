"""A LeRobotDataset copied with per-frame columns added (e.g. fidex's joint estimates), readable by
LeRobot's own loader; the source is never modified.

Every data parquet gains the new columns (float32 vectors, NaN in the rows of episodes given no
values); info.json gains their features; meta/stats.json their statistics over the frames given
(v3.0), and the per-episode statistics gain them too (v3.0: `stats/<column>/<stat>` columns of the
episodes metadata, null for episodes given no values; v2.1: meta/episodes_stats.jsonl). Videos
are hard links where the file system allows (else copies): do not edit them in place. The copy
is built beside `out_root` and renamed into place only when complete.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fidex_graph.recordings.episode import RecordingError
from fidex_graph.recordings.lerobot_dataset import (EPISODES_DIR, INFO_PATH, STATE_KEY, episode_entries, is_v3,
                                                    read_info, read_jsonl, read_parquet)

STATS_PATH = "meta/stats.json"
LEGACY_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"
QUANTILES = (1, 10, 50, 90, 99)  # LeRobot's q01 ... q99
HF_METADATA = b"huggingface"  # the `datasets` library's feature description in a parquet's schema metadata


def write_dataset_copy(source_root: Path, out_root: Path, added: dict[int, dict[str, np.ndarray]],
                       features: dict[str, dict]) -> None:
    """Copy the dataset at `source_root` to `out_root` (absent or an empty folder) with the columns of
    `features` ({column: {"dtype": "float32", "shape": [n], "names": [...] or None}}) added to every frame:
    added[episode_index][column] is that episode's (frames, n) values in frame order; rows of other
    episodes, and columns an episode does not give, are NaN."""
    source_root, out_root = Path(source_root), Path(out_root)
    info = read_info(source_root)
    _check_destination(source_root, out_root)
    columns = _check_features(features, info)
    lengths = {i: e.length for i, e in episode_entries(source_root, info, None).items()}
    added = _checked_values(added, columns, lengths)
    partial = out_root.with_name(f".{out_root.name}.partial-{os.getpid()}")
    shutil.rmtree(partial, ignore_errors=True)
    try:
        partial.mkdir(parents=True)
        _copy_with_columns(source_root, partial, info, features, columns, added)
        if out_root.exists():
            out_root.rmdir()
        partial.rename(out_root)
    except OSError as err:
        shutil.rmtree(partial, ignore_errors=True)
        raise RecordingError(f"{out_root}: cannot write the copy ({err.strerror or err}"
                             f"{': ' + str(err.filename) if err.filename else ''})") from None
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise


def _copy_with_columns(source_root: Path, out: Path, info: dict, features: dict[str, dict], columns: dict[str, int],
                       added: dict[int, dict[str, np.ndarray]]) -> None:
    filled = {(e, c): 0 for e, cols in added.items() for c in cols}
    for path in sorted(source_root.rglob("*")):
        relative = path.relative_to(source_root)
        target = out / relative
        if path.is_dir():
            target.mkdir(parents=True, exist_ok=True)
        elif relative.parts[0] == "data" and path.suffix == ".parquet":
            _add_columns(path, target, added, columns, filled)
        elif relative.parts[0] == "videos":
            _link_or_copy(path, target)
        elif relative.as_posix() not in (INFO_PATH, STATS_PATH, LEGACY_EPISODES_STATS_PATH) and not (
                is_v3(info) and relative.as_posix().startswith(EPISODES_DIR + "/")):
            shutil.copy2(path, target)
    short = [(e, c, n) for (e, c), n in filled.items() if n != len(added[e][c])]
    if short:
        e, c, n = short[0]
        raise RecordingError(f"{source_root}: episode {e} has {n} rows in data/, but {len(added[e][c])} values "
                             f"of {c} were given")
    episode_stats = {e: {c: column_stats(v) for c, v in cols.items()} for e, cols in added.items()}
    _write_metadata(source_root, out, features, columns, added, episode_stats)


def column_stats(values: np.ndarray) -> dict[str, list] | None:
    """LeRobot's statistics of (frames, n) values, each dimension over the frames where it is finite:
    min, max, mean, std, quantiles (exact here; LeRobot's own come from histograms) and count, the
    frames with any finite value. A dimension never finite (a joint without a map) is NaN in every
    statistic, as LeRobot's numpy would give; None if no frame has a finite value."""
    values = np.asarray(values, float)
    finite = np.isfinite(values)
    count = int(np.any(finite, axis=1).sum())
    if not count:
        return None
    masked = np.where(finite, values, np.nan)
    with warnings.catch_warnings():  # an all-NaN dimension: NaN is the answer, not a warning
        warnings.simplefilter("ignore", RuntimeWarning)
        stats = {"min": np.nanmin(masked, 0), "max": np.nanmax(masked, 0), "mean": np.nanmean(masked, 0),
                 "std": np.nanstd(masked, 0)}
        stats.update({f"q{q:02d}": np.nanquantile(masked, q / 100, axis=0) for q in QUANTILES})
    return {**{k: v.tolist() for k, v in stats.items()}, "count": [count]}


# ------------------------------------------------------------------ checks


def _check_destination(source_root: Path, out_root: Path) -> None:
    if out_root.exists() and (not out_root.is_dir() or any(out_root.iterdir())):
        raise RecordingError(f"{out_root}: exists and is not an empty folder (the copy needs a new one)")
    source, out = source_root.resolve(), out_root.resolve()
    if out == source or source in out.parents:
        raise RecordingError(f"{out_root}: inside the dataset it would copy ({source_root})")


def _check_features(features: dict[str, dict], info: dict) -> dict[str, int]:
    """{column: n} of the features to add; RecordingError for any the dataset cannot take."""
    columns = {}
    for key, feature in features.items():
        shape = feature.get("shape")
        if key in info["features"]:
            raise RecordingError(f"{INFO_PATH}: the dataset already has a column {key} (write from the original "
                                 f"dataset, not from a copy written before)")
        if "/" in key or not key:
            raise RecordingError(f"column {key!r}: LeRobot feature names are non-empty, without '/'")
        if feature.get("dtype") != "float32" or not (isinstance(shape, (list, tuple)) and len(shape) == 1 and
                                                   int(shape[0]) > 0):
            raise RecordingError(f"column {key}: only float32 vectors can be added (dtype float32, shape [n])")
        names = feature.get("names")
        if names is not None and (not isinstance(names, (list, tuple)) or len(names) != int(shape[0])):
            raise RecordingError(f"column {key}: {len(names) if isinstance(names, (list, tuple)) else 'no list of'} "
                                 f"names for shape {list(shape)}")
        columns[key] = int(shape[0])
    if not columns:
        raise RecordingError("no columns to add")
    return columns


def _checked_values(added: dict[int, dict[str, np.ndarray]], columns: dict[str, int],
                    lengths: dict[int, int]) -> dict[int, dict[str, np.ndarray]]:
    checked = {}
    for episode, values in added.items():
        if episode not in lengths:
            raise RecordingError(f"episode {episode}: not in the dataset (it has {len(lengths)} episodes)")
        checked[episode] = {}
        for column, array in values.items():
            if column not in columns:
                raise RecordingError(f"episode {episode}: column {column} is not among the features to add")
            array = np.asarray(array, np.float32)
            if array.shape != (lengths[episode], columns[column]):
                raise RecordingError(f"episode {episode}: {column} has shape {array.shape}; the episode needs "
                                     f"({lengths[episode]}, {columns[column]})")
            checked[episode][column] = array
    return checked


# ------------------------------------------------------------------ data


def _add_columns(source: Path, target: Path, added: dict, columns: dict[str, int],
                 filled: dict[tuple[int, str], int]) -> None:
    """Rewrite one data parquet with the new columns, batch by batch (memory stays flat)."""
    try:
        parquet = pq.ParquetFile(source)
        schema = parquet.schema_arrow
        for needed in ("episode_index", "frame_index"):
            if needed not in schema.names:
                raise RecordingError(f"{source}: no column {needed}")
        fields = [pa.field(c, pa.list_(pa.float32(), n)) for c, n in columns.items()]
        out_schema = pa.schema(list(schema) + fields, metadata=_hf_metadata(schema, fields))
        with pq.ParquetWriter(target, out_schema, compression="snappy") as writer:
            for batch in parquet.iter_batches():
                episodes = batch.column("episode_index").to_numpy()
                frames = batch.column("frame_index").to_numpy()
                new = []
                for column, n in columns.items():
                    values = np.full((batch.num_rows, n), np.nan, np.float32)
                    for episode in np.unique(episodes):
                        given = added.get(int(episode), {}).get(column)
                        if given is None:
                            continue
                        rows = episodes == episode
                        if frames[rows].max() >= len(given) or frames[rows].min() < 0:
                            raise RecordingError(f"{source}: episode {episode} has frame_index {frames[rows].max()} "
                                                 f"but {len(given)} values of {column} were given")
                        values[rows] = given[frames[rows]]
                        filled[(int(episode), column)] += int(rows.sum())
                    new.append(pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), n))
                table = pa.Table.from_batches([batch])
                for field, array in zip(fields, new):
                    table = table.append_column(field, array)
                writer.write_table(table)
    except (OSError, pa.ArrowException) as err:
        raise RecordingError(f"{source}: cannot rewrite ({' '.join(str(err).split())})") from None


def _hf_metadata(schema: pa.Schema, fields: list[pa.Field]) -> dict | None:
    """The schema metadata with the `datasets` feature description extended to the new columns (each
    described like an existing column of the same arrow type), or without that description when no
    column gives a model."""
    metadata = dict(schema.metadata or {})
    if HF_METADATA not in metadata:
        return metadata or None
    try:
        described = json.loads(metadata[HF_METADATA])
        known = described["info"]["features"]
        for field in fields:
            model = next(name for name in schema.names if schema.field(name).type.equals(field.type) and name in known)
            known[field.name] = known[model]
        metadata[HF_METADATA] = json.dumps(described).encode()
    except (ValueError, KeyError, TypeError, StopIteration):
        del metadata[HF_METADATA]  # `datasets` then reads the arrow types, which say the same
    return metadata


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)


# ------------------------------------------------------------------ metadata


def _write_metadata(source_root: Path, out: Path, features: dict[str, dict], columns: dict[str, int], added: dict,
                    episode_stats: dict[int, dict[str, dict | None]]) -> None:
    info = json.loads((source_root / INFO_PATH).read_text())
    per_feature_fps = "fps" in info["features"].get(STATE_KEY, {})  # datasets converted from v2.1 carry one
    for column, n in columns.items():
        names = features[column].get("names")
        info["features"][column] = {"dtype": "float32", "shape": [n], "names": None if names is None else list(names),
                                    **({"fps": info["fps"]} if per_feature_fps else {})}
    _write_json(out / INFO_PATH, info)
    dataset_stats = {c: column_stats(np.concatenate([v[c] for v in added.values() if c in v] or
                                                    [np.empty((0, n), np.float32)])) for c, n in columns.items()}
    stats_path = source_root / STATS_PATH
    if stats_path.exists() or is_v3(info):
        stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
        stats.update({c: s for c, s in dataset_stats.items() if s is not None})
        _write_json(out / STATS_PATH, stats, allow_nan=True)  # LeRobot's json writes and reads NaN
    if is_v3(info):
        for path in sorted((source_root / EPISODES_DIR).rglob("*")):
            target = out / path.relative_to(source_root)
            if path.is_dir():
                target.mkdir(parents=True, exist_ok=True)
            elif path.suffix == ".parquet":
                _add_episode_stats(path, target, columns, episode_stats)
            else:
                shutil.copy2(path, target)
    elif (source_root / LEGACY_EPISODES_STATS_PATH).exists():
        lines = read_jsonl(source_root / LEGACY_EPISODES_STATS_PATH)
        for line in lines:
            mine = episode_stats.get(line.get("episode_index"), {})
            line.setdefault("stats", {}).update({c: s for c, s in mine.items() if s is not None})
        (out / LEGACY_EPISODES_STATS_PATH).write_text("".join(json.dumps(line) + "\n" for line in lines))


def _add_episode_stats(source: Path, target: Path, columns: dict[str, int],
                       episode_stats: dict[int, dict[str, dict | None]]) -> None:
    table = read_parquet(source, pq.read_schema(source).names, "the episodes metadata")
    episodes = table.column("episode_index").to_pylist()
    for column in columns:
        for stat in ("min", "max", "mean", "std", "count", *(f"q{q:02d}" for q in QUANTILES)):
            values = [(episode_stats.get(e, {}).get(column) or {}).get(stat) for e in episodes]
            table = table.append_column(f"stats/{column}/{stat}",
                                        pa.array(values, pa.list_(pa.int64() if stat == "count" else pa.float64())))
    pq.write_table(table, target, compression="snappy")


def _write_json(path: Path, data, allow_nan: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, allow_nan=allow_nan))

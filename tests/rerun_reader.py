"""Test-only: read an .rrd back through Rerun's own API, whichever of its two readers this rerun-sdk has.

rerun-sdk 0.24-0.26 (what LeRobot 0.4.4 allows) reads recordings through rerun.dataframe;
0.46 dropped that for rerun.chunk.RrdReader. Both give, per entity and component, Arrow lists of
the logged instances.
"""

from __future__ import annotations

from pathlib import Path

Recording = dict[str, dict[str, dict[int | None, list]]]  # entity -> "Archetype:field" -> frame (None: static) -> instances


def read_recording(path: Path, timeline: str = "frame") -> Recording:
    try:
        from rerun.chunk import RrdReader
    except ImportError:
        return _read_with_dataframe(path, timeline)
    out: Recording = {}
    for chunk in RrdReader(str(path)).stream():
        batch = chunk.to_record_batch()
        components = [name for name in batch.schema.names if ":" in name and not name.startswith("rerun.")]
        if chunk.is_static:
            frames = [None] * batch.num_rows
        elif timeline in batch.schema.names:
            frames = batch.column(timeline).to_pylist()
        else:
            continue
        for name in components:
            for frame, value in zip(frames, batch.column(name).to_pylist()):
                if value is not None:
                    out.setdefault(chunk.entity_path, {}).setdefault(name, {})[frame] = value
    return out


def _read_with_dataframe(path: Path, timeline: str) -> Recording:
    import rerun.dataframe as dataframe

    recording = dataframe.load_recording(str(path))
    columns = recording.schema().component_columns()
    table = recording.view(index=timeline, contents="/**").select().read_all()
    frames = table.column(timeline).to_pylist()
    out: Recording = {}
    for column in columns:
        if column.name not in table.schema.names:
            continue
        for frame, value in zip(frames, table.column(column.name).to_pylist()):
            if value is not None:
                out.setdefault(column.entity_path, {}).setdefault(column.component, {})[
                    None if column.is_static else frame] = value
    return out

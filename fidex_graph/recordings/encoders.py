"""Encoder readings files: a .json object {joint: rad} for every image, or a .jsonl file with one
such object per image or frame, in order (`fidex estimate --encoders`, `fidex smooth --encoders`).
Readings are angles under the current calibration: true angle = reading + offset."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from fidex_graph.recordings.episode import RecordingError


def read_encoders(path: Path, image_count: int, what: str = "images") -> list[dict[str, float]]:
    """One readings dict per image (or frame: `what` names them in messages) from a .json (shared) or
    .jsonl (one line each) file; a .jsonl must have `image_count` lines unless that is 0."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as err:
        raise RecordingError(f"cannot read encoder file {path}: {getattr(err, 'strerror', None) or err}") from None
    if path.suffix == ".jsonl":
        rows = [_reading(line, path, number) for number, line in enumerate(text.splitlines(), 1) if line.strip()]
        if image_count and len(rows) != image_count:
            raise RecordingError(f"{path} has {len(rows)} readings for {image_count} {what}")
    else:
        rows = [_reading(text, path, None)] * max(image_count, 1)
    return rows


def readings_array(rows: list[dict[str, float]], path: Path) -> tuple[tuple[str, ...], np.ndarray]:
    """The joint names (in the first row's order) and the (rows, joints) array of readings in rad;
    RecordingError if a row names other joints than the first."""
    if not rows:
        raise RecordingError(f"{path} has no readings")
    names = tuple(rows[0])
    for number, row in enumerate(rows, 1):
        if set(row) != set(names):
            raise RecordingError(f"{path} line {number} names {sorted(row)}; line 1 names {sorted(names)}")
    return names, np.array([[row[name] for name in names] for row in rows], dtype=float).reshape(len(rows), len(names))


def _reading(text: str, path: Path, line: int | None) -> dict[str, float]:
    """One {joint: radians} object; RecordingError naming the file (and line) for anything else."""
    where = f"{path}" + (f" line {line}" if line is not None else "")
    try:
        row = json.loads(text, parse_constant=lambda name: math.nan)
    except json.JSONDecodeError as err:
        raise RecordingError(f"{where}: not valid JSON ({err.msg}, line {err.lineno})") from None
    except (ValueError, RecursionError):  # an integer of thousands of digits; nesting deeper than Python's stack
        raise RecordingError(f"{where}: not a JSON object of joint angles") from None
    if not isinstance(row, dict) or not all(_finite(v) for v in row.values()):
        raise RecordingError(f"{where}: each reading must be an object {{joint: radians}} of finite numbers")
    return {name: float(value) for name, value in row.items()}


def _finite(value) -> bool:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    return abs(value) < 1e300 if isinstance(value, int) else math.isfinite(value)

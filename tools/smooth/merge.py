"""What `fidex smooth` writes over all of a dataset's episodes: the motor map and the dataset copy."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fidex_graph.solve import motor_map
from fidex_graph.recordings import write_dataset_copy
from fidex_graph.model.robots import Robot

FIDEX_COLUMN = "observation.state.fidex"
SIGMA_COLUMN = "observation.state.fidex_sigma"


def combined_maps(outcomes, joint_count: int) -> list[motor_map.JointMap | None]:
    """Per joint, the episodes' maps in one: scale and offset weighted by their inverse variances.

    The episodes share one arm and one calibration, so their maps estimate the same line; where
    they disagree by more than their sigmas allow (a servo re-homed between episodes), the sigmas
    grow by the spread (the Birge ratio) rather than claim a precision the episodes contradict.
    Episodes disagreeing on the sign leave the joint unmapped: its readings are not one servo's.
    A dataset has one unit: where some episodes found the joint's scale to be a degree, only they
    count, since an episode too short to tell fits another slope and its offset is the intercept
    of that wrong line."""
    out = []
    for j in range(joint_count):
        maps = [o.motor_map[j] for o in outcomes if o.motor_map is not None and o.motor_map[j] is not None]
        maps = [m for m in maps if m.scale_sigma and m.offset_sigma_rad]
        in_degrees = [m for m in maps if m.units == motor_map.DEGREES]
        maps = in_degrees or maps
        if not maps or len({np.sign(m.scale) for m in maps}) > 1:
            out.append(None)
            continue
        scale, scale_sigma = _weighted([m.scale for m in maps], [m.scale_sigma for m in maps])
        offset, offset_sigma = _weighted([m.offset_rad for m in maps], [m.offset_sigma_rad for m in maps])
        plays = [m.play_rad for m in maps if m.play_rad is not None]
        units = motor_map.DEGREES if all(m.units == motor_map.DEGREES for m in maps) else None
        out.append(motor_map.JointMap(scale, offset, scale_sigma, offset_sigma,
                                      float(np.mean(plays)) if plays else None, sum(m.frames for m in maps), units))
    return out


def _weighted(values: list[float], sigmas: list[float]) -> tuple[float, float]:
    values, weights = np.asarray(values, float), 1.0 / np.square(sigmas)
    mean = float(np.sum(weights * values) / np.sum(weights))
    sigma = float(1.0 / np.sqrt(np.sum(weights)))
    if len(values) > 1:
        birge = np.sqrt(np.sum(weights * np.square(values - mean)) / (len(values) - 1))
        sigma *= max(1.0, float(birge))
    return mean, sigma


def write_motor_map(path: Path, robot: Robot, maps: list[motor_map.JointMap | None], source: str) -> None:
    motor_map.write(path, robot.model.joint_names, maps, source)


def dataset_columns(maps: list[motor_map.JointMap | None], outcome, width: int) -> dict[str, np.ndarray] | None:
    """observation.state.fidex and observation.state.fidex_sigma (frames, width) in the dataset's
    units and order: each joint's smoothed angle through the inverse of the dataset's motor map, in
    the column of its reading (NaN for a joint without a map, and for readings that are no joint)."""
    if outcome.reading_columns is None:
        return None
    values = np.full((len(outcome.angles), width), np.nan)
    sigmas = np.full_like(values, np.nan)
    for j, (joint_map, column) in enumerate(zip(maps, outcome.reading_columns)):
        if joint_map is None or column is None:
            continue
        values[:, column] = (outcome.angles[:, j] - joint_map.offset_rad) / joint_map.scale
        sigmas[:, column] = outcome.angle_sigmas[:, j] / abs(joint_map.scale)
    return {FIDEX_COLUMN: values.astype(np.float32), SIGMA_COLUMN: sigmas.astype(np.float32)}


def write_dataset(source_root: Path, out_root: Path, outcomes, episodes, maps: list[motor_map.JointMap | None]) -> None:
    """A copy of the dataset with each smoothed episode's state and sigma added in the dataset's
    units and order, through the map of all episodes (episodes not smoothed get NaN rows)."""
    names = list(episodes[0].reading_names)
    feature = {"dtype": "float32", "shape": [len(names)], "names": names}
    added = {o.index: columns for o in outcomes if (columns := dataset_columns(maps, o, len(names))) is not None}
    write_dataset_copy(source_root, out_root, added, {FIDEX_COLUMN: feature, SIGMA_COLUMN: dict(feature)})

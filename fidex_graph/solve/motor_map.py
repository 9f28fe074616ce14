"""The motor map of a recording: how each joint's readings in the recording's own units map to URDF angles.

LeRobot records `observation.state` in its own units (degrees around its mid-range zero in
0.4.4, +-100 before, the gripper in percent of its range) and some servos count against the
URDF's axis, so a recording's readings are angles only through a map per joint,

    URDF angle = scale * reading + offset - play * side

(the reading model of fidex_graph.graph.reading_model, the side of the play from the readings'
history). A first fit comes from the causal pass's vision angles against the readings: the line
most frames agree with (RANSAC over pairs of frames), so that stretches the causal pass got
wrong (a lost track, a wrong kinematic branch) do not bend it; then a robust fit of scale, offset
and play through those frames, the play where the joint was seen on both sides of it; the batch
solve then refines them with everything else. A joint is claimed only when
the recording observed it moving over enough of its range to fix a line; the others get no map.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fidex_graph.graph.config import TrackerConfig
from fidex_graph.graph.reading_model import UNKNOWN, play_sides

SCHEMA = "fidex.motor_map/1"
# A joint's map is fitted only from frames where the image fixes its angle better than this (rad)...
OBSERVED_SIGMA_RAD = np.radians(1.0)
# ...in at least this many frames, over a span of at least this much of its angle (rad).
MIN_FRAMES = 20
MIN_SPAN_RAD = np.radians(10.0)
# The play is fitted where at least this many of those frames lie on each side of it.
MIN_SIDE_FRAMES = 5
# Residuals beyond this (rad) weigh less in the robust fit: a frame whose link crosses its play, or vision's miss...
HUBER_RAD = np.radians(1.0)
# ...and a frame this far off a line (rad) does not agree with it: the play both ways and vision's error.
INLIER_RAD = np.radians(2.5)
RANSAC_PAIRS = 300
# LeRobot 0.4.4 records arm joints in degrees: when most fitted arm joints' scales lie this close
# (a share) to a degree, every arm joint's is taken to be one exactly, its sign still fitted.
DEGREE = np.pi / 180
DEGREE_TOLERANCE = 0.03
DEGREES = "degrees"  # JointMap.units of a scale taken as exactly a degree; None: the scale is estimated


@dataclass(frozen=True)
class JointMap:
    scale: float  # rad per reading unit; its sign says which way the servo counts
    offset_rad: float
    scale_sigma: float | None = None
    offset_sigma_rad: float | None = None
    play_rad: float | None = None
    frames: int = 0  # frames that observed the joint
    units: str | None = None  # DEGREES: the scale is exactly +-1 degree per unit; None: estimated

    def angle(self, reading):
        return self.scale * np.asarray(reading, float) + self.offset_rad


def fit(angles: np.ndarray, sigmas: np.ndarray, readings: np.ndarray, trusted: np.ndarray | None = None,
        free_scale: np.ndarray | None = None, rng: np.random.Generator | None = None,
        tracking: TrackerConfig = TrackerConfig()) -> list[JointMap | None]:
    """Per joint, the map angle = scale * reading + offset - play * side through the frames that
    observe it (angles, sigmas (T, n) rad; readings (T, n) in the recording's units, in time order;
    `trusted` (T, n) the angles to use at all, default every one); None where the recording does
    not fix one. The sides come from the readings with `tracking`'s thresholds (rad, turned into
    reading units by each line's scale); the play is None where the joint was not seen on both.

    Joints not in `free_scale` (n,) bool (default: none is free) are arm joints sharing one unit:
    when most of them fit a degree, each is fitted again with its scale exactly +-1 degree, and
    one that agrees with neither sign gets no map (its readings are not that joint's)."""
    rng = np.random.default_rng(0) if rng is None else rng
    count = angles.shape[1]
    trusted = np.ones(angles.shape, bool) if trusted is None else trusted
    free_scale = np.zeros(count, bool) if free_scale is None else free_scale
    seen = trusted & (sigmas < OBSERVED_SIGMA_RAD) & np.isfinite(angles) & np.isfinite(readings)
    lines = [_consensus_line(readings[seen[:, j], j], angles[seen[:, j], j], rng) for j in range(count)]
    arm = [j for j in range(count) if not free_scale[j] and lines[j] is not None]
    in_degrees = [j for j in arm if abs(abs(lines[j][0]) / DEGREE - 1) <= DEGREE_TOLERANCE]
    if len(in_degrees) >= 2 and len(in_degrees) > len(arm) / 2:
        for j in range(count):
            if not free_scale[j]:
                lines[j] = _degree_line(readings[seen[:, j], j], angles[seen[:, j], j])
    maps = []
    for j, line in enumerate(lines):
        if line is None:
            maps.append(None)
            continue
        slope, inliers, in_degrees = line
        unit = abs(slope)  # a servo counting against the joint's axis (slope < 0) moves it the other way
        sides = np.sign(slope) * play_sides(readings[:, j], tracking.moving_reading_rad / unit,
                                            tracking.play_crossed_rad / unit)[0]
        x, y, s = (a[seen[:, j]][inliers] for a in (readings[:, j], angles[:, j], sides))
        scale, offset, play = _line_with_play(x, y, s, slope if in_degrees else None)
        maps.append(JointMap(scale, offset, play_rad=play, frames=int(inliers.sum()),
                             units=DEGREES if in_degrees else None))
    return maps


def _consensus_line(x: np.ndarray, y: np.ndarray, rng: np.random.Generator):
    """(a, inliers, False): the slope of the line y = a x + b most points lie within INLIER_RAD of,
    and those points; None when fewer than MIN_FRAMES agree on one or they span less than MIN_SPAN_RAD."""
    if len(x) < MIN_FRAMES:
        return None
    best = np.zeros(len(x), bool)
    for _ in range(RANSAC_PAIRS):
        i, k = rng.choice(len(x), 2, replace=False)
        if x[i] == x[k]:
            continue
        a = (y[k] - y[i]) / (x[k] - x[i])
        inliers = np.abs(y - (a * x + (y[i] - a * x[i]))) < INLIER_RAD
        if inliers.sum() > best.sum():
            best = inliers
    if best.sum() < MIN_FRAMES or np.ptp(y[best]) < MIN_SPAN_RAD or np.ptp(x[best]) == 0:
        return None
    a, _ = _robust_fit(np.stack([x[best], np.ones(int(best.sum()))], axis=1), y[best])
    return float(a), best, False


def _degree_line(x: np.ndarray, y: np.ndarray):
    """(+-DEGREE, inliers, True): of the two lines of slope +-1 degree, the one more points agree
    with, and those points; None as _consensus_line."""
    if not len(x):
        return None
    best = None
    for a in (DEGREE, -DEGREE):
        residual = y - a * x
        # Every point proposes an intercept; the one most others lie near wins (counted on the sorted residuals).
        ordered = np.sort(residual)
        support = np.searchsorted(ordered, residual + INLIER_RAD, "left") - \
            np.searchsorted(ordered, residual - INLIER_RAD, "right")
        inliers = np.abs(residual - residual[np.argmax(support)]) < INLIER_RAD
        if best is None or inliers.sum() > best[1].sum():
            best = (a, inliers)
    a, inliers = best
    if inliers.sum() < MIN_FRAMES or np.ptp(y[inliers]) < MIN_SPAN_RAD:
        return None
    return a, inliers, True


def _line_with_play(x: np.ndarray, y: np.ndarray, sides: np.ndarray, slope: float | None):
    """(scale, offset, play or None) of y = scale * x + offset - play * side by a robust fit; `slope`
    given: the scale is that. The play is fitted from the frames on a known side where both sides
    have MIN_SIDE_FRAMES; otherwise every frame fits the line alone and the play stays unknown."""
    with_play = min(np.sum(sides > 0), np.sum(sides < 0)) >= MIN_SIDE_FRAMES
    rows = sides != UNKNOWN if with_play else np.ones(len(x), bool)
    columns = ([] if slope is not None else [x[rows]]) + [np.ones(int(rows.sum()))] + \
        ([-sides[rows]] if with_play else [])
    target = y[rows] - (slope * x[rows] if slope is not None else 0.0)
    coefficients = list(_robust_fit(np.stack(columns, axis=1), target))
    scale = slope if slope is not None else coefficients.pop(0)
    offset = coefficients.pop(0)
    return float(scale), float(offset), float(coefficients[0]) if with_play else None


def _robust_fit(design: np.ndarray, y: np.ndarray, iterations: int = 20) -> np.ndarray:
    """The coefficients c of y = design @ c by iteratively reweighted least squares with a Huber weight."""
    weights = np.ones(len(y))
    for _ in range(iterations):
        root = np.sqrt(weights)
        coefficients, *_ = np.linalg.lstsq(design * root[:, None], y * root, rcond=None)
        residual = np.abs(y - design @ coefficients)
        weights = np.minimum(1.0, HUBER_RAD / np.maximum(residual, 1e-12))
    return coefficients


def to_json(joint_names: tuple[str, ...], maps: list[JointMap | None], source: str) -> dict:
    """The motor map file (DIR/motor_map.json): the joints the recording fixed, each with its sigmas."""
    joints = {}
    for name, joint_map in zip(joint_names, maps):
        if joint_map is None:
            continue
        joints[name] = {"scale": joint_map.scale, "offset_rad": joint_map.offset_rad,
                        "scale_sigma": joint_map.scale_sigma, "offset_sigma_rad": joint_map.offset_sigma_rad,
                        "play_rad": joint_map.play_rad, "frames": joint_map.frames,
                        "units": joint_map.units or "estimated"}
    return {"schema": SCHEMA, "meaning": "URDF angle (rad) = scale * reading + offset_rad - play_rad * side, readings "
                                         "in the recording's own units, side +1 after a motion towards positive "
                                         "angles, -1 after one towards negative", "source": source, "joints": joints}


def write(path: Path, joint_names: tuple[str, ...], maps: list[JointMap | None], source: str) -> None:
    path.write_text(json.dumps(to_json(joint_names, maps, source), indent=2) + "\n")

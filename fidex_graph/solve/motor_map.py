"""The motor map of a recording: how each joint's readings in the recording's own units map to URDF angles.

LeRobot records `observation.state` in its own units (degrees around its mid-range zero in
0.4.4, +-100 before, the gripper in percent of its range) and some servos count against the
URDF's axis, so a recording's readings are angles only through a map per joint,

    URDF angle = scale * reading + offset      (up to the gear play, as everywhere else).

A first fit comes from the causal pass's vision angles against the readings: the line most
frames agree with (RANSAC over pairs of frames, then a robust fit through those frames), so that
stretches the causal pass got wrong (a lost track, a wrong kinematic branch) do not bend it; the
batch solve then refines scale and offset with everything else. A joint is claimed only when
the recording observed it moving over enough of its range to fix a line; the others get no map.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

SCHEMA = "fidex.motor_map/1"
# A joint's map is fitted only from frames where the image fixes its angle better than this (rad)...
OBSERVED_SIGMA_RAD = np.radians(1.0)
# ...in at least this many frames, over a span of at least this much of its angle (rad).
MIN_FRAMES = 20
MIN_SPAN_RAD = np.radians(10.0)
# Residuals beyond this (rad) weigh less in the robust fit: about the gear play either way...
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
        free_scale: np.ndarray | None = None, rng: np.random.Generator | None = None) -> list[JointMap | None]:
    """Per joint, the line angle = scale * reading + offset through the frames that observe it
    (angles, sigmas (T, n) rad; readings (T, n) in the recording's units; `trusted` (T, n) the
    angles to use at all, default every one); None where the recording does not fix one.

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
    return [None if line is None else JointMap(line[0], line[1], frames=line[2],
                                                 units=DEGREES if line[3] else None) for line in lines]


def _consensus_line(x: np.ndarray, y: np.ndarray, rng: np.random.Generator):
    """(a, b, inliers, False): the line y = a x + b most points lie within INLIER_RAD of, refined
    through them; None when fewer than MIN_FRAMES agree on one or they span less than MIN_SPAN_RAD."""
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
    a, b = _robust_line(x[best], y[best])
    return a, b, int(best.sum()), False


def _degree_line(x: np.ndarray, y: np.ndarray):
    """(+-DEGREE, b, inliers, True): of the two lines of slope +-1 degree, the one more points agree
    with, its intercept their robust mean; None as _consensus_line."""
    best = None
    for a in (DEGREE, -DEGREE):
        residual = y - a * x
        if not len(x):
            return None
        # Every point proposes an intercept; the one most others lie near wins.
        support = np.abs(residual[:, None] - residual[None, :]) < INLIER_RAD
        inliers = support[np.argmax(support.sum(axis=1))]
        if best is None or inliers.sum() > best[2].sum():
            best = (a, residual, inliers)
    a, residual, inliers = best
    if inliers.sum() < MIN_FRAMES or np.ptp(y[inliers]) < MIN_SPAN_RAD:
        return None
    return a, _huber_mean(residual[inliers]), int(inliers.sum()), True


def _huber_mean(values: np.ndarray, iterations: int = 20) -> float:
    mean = float(np.median(values))
    for _ in range(iterations):
        weights = np.minimum(1.0, HUBER_RAD / np.maximum(np.abs(values - mean), 1e-12))
        mean = float(np.sum(weights * values) / np.sum(weights))
    return mean


def _robust_line(x: np.ndarray, y: np.ndarray, iterations: int = 20) -> tuple[float, float]:
    """y = a x + b by iteratively reweighted least squares with a Huber weight."""
    weights = np.ones_like(x)
    design = np.stack([x, np.ones_like(x)], axis=1)
    for _ in range(iterations):
        root = np.sqrt(weights)
        (a, b), *_ = np.linalg.lstsq(design * root[:, None], y * root, rcond=None)
        residual = np.abs(y - (a * x + b))
        weights = np.minimum(1.0, HUBER_RAD / np.maximum(residual, 1e-12))
    return float(a), float(b)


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
    return {"schema": SCHEMA, "meaning": "URDF angle (rad) = scale * reading + offset_rad, readings in the "
                                         "recording's own units", "source": source, "joints": joints}


def write(path: Path, joint_names: tuple[str, ...], maps: list[JointMap | None], source: str) -> None:
    path.write_text(json.dumps(to_json(joint_names, maps, source), indent=2) + "\n")

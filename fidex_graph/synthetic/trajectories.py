"""Smooth joint trajectories for recordings: random waypoints joined by minimum-jerk moves.

A waypoint is a pose in the robot's working range with the arm above its mount
(fidex_graph.synthetic.scenes.sample_angles), optionally one that a given camera sees well; the arm
moves between waypoints along minimum-jerk profiles (zero velocity and acceleration at both
ends) no faster than a speed limit, and rests a while at some of them. Angles in radians,
times in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import MIN_FACING_BOARDS, MAX_SAMPLING_ATTEMPTS, Scene, SceneError, facing_boards, \
    sample_angles

# Minimum-jerk peak speed over mean speed: max of d/dtau (10 tau^3 - 15 tau^4 + 6 tau^5).
MIN_JERK_PEAK = 1.875


@dataclass(frozen=True)
class Trajectory:
    stamps: np.ndarray  # (T,) s from the start
    angles: np.ndarray  # (T, n) rad, model joint order
    velocities: np.ndarray  # (T, n) rad/s

    def __len__(self) -> int:
        return len(self.stamps)


def min_jerk(start: np.ndarray, goal: np.ndarray, duration_s: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angles (T, n) and velocities (T, n) of a minimum-jerk move from start to goal at times t in [0, duration]."""
    tau = np.clip(t / duration_s, 0.0, 1.0)[:, None]
    shape = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    rate = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration_s
    return start + shape * (goal - start), rate * (goal - start)


def waypoint_trajectory(robot: Robot, rng: np.random.Generator, seconds: float, rate_hz: float, *,
                        start: np.ndarray | None = None, max_speed_rad_s: float = 0.8,
                        rest_s: tuple[float, float] = (0.0, 0.6), min_move_s: float = 0.8,
                        seen_by: Scene | None = None) -> Trajectory:
    """A trajectory sampled at `rate_hz` for `seconds`, from `start` (default: a waypoint).

    Each move lasts long enough that no joint's peak speed exceeds `max_speed_rad_s` (and at
    least `min_move_s`), then the arm rests for a time uniform in `rest_s`. With `seen_by` (a
    scene whose camera and intrinsics are used, its angles ignored) every waypoint shows at least
    MIN_FACING_BOARDS boards facing that camera, as a user keeps the arm in view.
    """
    if seconds <= 0 or rate_hz <= 0 or max_speed_rad_s <= 0:
        raise ValueError("seconds, rate_hz and max_speed_rad_s must be positive")
    stamps = np.arange(int(round(seconds * rate_hz))) / rate_hz
    position = _waypoint(robot, rng, seen_by) if start is None else np.asarray(start, float)
    angles, velocities = np.empty((len(stamps), len(position))), np.zeros((len(stamps), len(position)))
    t0 = 0.0
    filled = 0
    while filled < len(stamps):
        goal = _waypoint(robot, rng, seen_by)
        duration = max(min_move_s, MIN_JERK_PEAK * np.max(np.abs(goal - position)) / max_speed_rad_s)
        rest = rng.uniform(*rest_s)
        inside = (stamps >= t0) & (stamps < t0 + duration + rest)
        moved, rate = min_jerk(position, goal, duration, stamps[inside] - t0)
        angles[inside], velocities[inside] = moved, rate
        filled += int(np.count_nonzero(inside))
        position, t0 = goal, t0 + duration + rest
    return Trajectory(stamps, angles, velocities)


def _waypoint(robot: Robot, rng: np.random.Generator, seen_by: Scene | None) -> np.ndarray:
    for _ in range(MAX_SAMPLING_ATTEMPTS):
        angles = sample_angles(robot, rng)
        if seen_by is None or len(facing_boards(robot, Scene(angles, seen_by.base_T_camera, seen_by.camera))) \
                >= MIN_FACING_BOARDS:
            return angles
    raise SceneError(f"no waypoint with {MIN_FACING_BOARDS} boards facing the camera in {MAX_SAMPLING_ATTEMPTS} draws")

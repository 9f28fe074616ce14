"""The actuator's safety envelope, as pure functions of plain values.

Everything here is in the encoders' calibrated frame (rad; true angle = reading + offset) and in
seconds on one monotonic clock the caller chooses. The joint limits are physical, true angles:
`SafetyLimits.in_calibrated_frame(offsets)` moves them into that frame. Nothing here raises on
bad input from the wire: a bad command or offset comes back rejected with a reason, never sent.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import NamedTuple

from fidex_graph.model.robots import Robot

ARM_MAX_OFFSET_RAD = 0.25  # a fair LeRobot calibration leaves arm joints a few degrees off
GRIPPER_MAX_OFFSET_RAD = 1.0  # half-turn homing can leave the jaw ~0.8 rad off (FACTS.md "Servos")


class SafetyConfigError(ValueError):
    """Limits that cannot describe a safe envelope."""


@dataclass(frozen=True)
class SafetyLimits:
    """Per-joint position bounds and per-command motion bounds, validated on construction."""

    lower: Mapping[str, float]  # lowest target sent, per joint (rad, calibrated frame: see in_calibrated_frame)
    upper: Mapping[str, float]  # highest target sent, per joint (rad, calibrated frame)
    max_offset_rad: Mapping[str, float]  # largest |calibration offset| accepted, per joint (rad)
    max_step_rad: float = 0.15  # largest move of a target away from the present reading, one command (rad)
    max_velocity_rad_s: float = 1.5  # and no more than this times the time since the last command (rad/s)
    command_stale_after_s: float = 0.5  # hold when no command has arrived for this long (s)
    estimate_stale_after_s: float = 1.0  # hold when no estimate has arrived for this long (s); inf: never

    def __post_init__(self):
        lower, upper, offsets = dict(self.lower), dict(self.upper), dict(self.max_offset_rad)
        if not lower or set(lower) != set(upper) or set(lower) != set(offsets):
            raise SafetyConfigError("lower, upper and max_offset_rad must name the same, non-empty set of joints")
        for name in lower:
            if not (math.isfinite(lower[name]) and math.isfinite(upper[name]) and lower[name] < upper[name]):
                raise SafetyConfigError(f"{name}: limits {lower[name]}..{upper[name]} rad must be finite, "
                                        "lower < upper")
            if not (math.isfinite(offsets[name]) and offsets[name] >= 0):
                raise SafetyConfigError(f"{name}: max_offset_rad {offsets[name]} must be finite and >= 0")
        for label in ("max_step_rad", "max_velocity_rad_s"):
            if not (math.isfinite(getattr(self, label)) and getattr(self, label) > 0):
                raise SafetyConfigError(f"{label} must be finite and > 0")
        for label in ("command_stale_after_s", "estimate_stale_after_s"):
            if not getattr(self, label) > 0:  # also refuses NaN; inf switches that watch off
                raise SafetyConfigError(f"{label} must be > 0")
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "max_offset_rad", offsets)

    @classmethod
    def from_robot(cls, robot: Robot, *, max_offset_rad: Mapping[str, float] | None = None,
                   **motion) -> "SafetyLimits":
        """The URDF's joint limits; offsets bounded by ARM_MAX_OFFSET_RAD, GRIPPER_MAX_OFFSET_RAD on the
        gripper joint (robot.toml's), unless `max_offset_rad` says otherwise per joint; `motion` sets the
        other fields."""
        model = robot.model
        offsets = {name: GRIPPER_MAX_OFFSET_RAD if name == robot.facts.gripper_joint else ARM_MAX_OFFSET_RAD
                   for name in model.joint_names}
        offsets.update(max_offset_rad or {})
        return cls(dict(zip(model.joint_names, model.lower.tolist())),
                   dict(zip(model.joint_names, model.upper.tolist())), offsets, **motion)

    def in_calibrated_frame(self, offsets: Mapping[str, float]) -> "SafetyLimits":
        """These limits, read as true angles, for targets in the encoders' frame: each joint's bounds
        minus its offset (true = reading + offset). Pass offsets check_offsets accepted; joints
        without one keep their bounds."""
        shift = {name: float(offsets.get(name, 0.0)) for name in self.lower}
        return replace(self, lower={name: value - shift[name] for name, value in self.lower.items()},
                       upper={name: value - shift[name] for name, value in self.upper.items()})


@dataclass(frozen=True)
class SafeCommand:
    """What to send and why anything was refused. If anything was refused, nothing is sent."""

    sent: dict[str, float]  # joint targets to send (rad, calibrated frame), within the limits
    rejected: list[str]  # one reason per refusal, for the log and the reply


def safe_command(targets: Mapping[str, float], current: Mapping[str, float], limits: SafetyLimits,
                 dt_s: float) -> SafeCommand:
    """Bound a command to the envelope.

    targets: joint name -> target (rad, calibrated frame), for any subset of the joints.
    current: the latest readings (rad, calibrated frame).
    dt_s: time since the previous command was sent (s).

    Each target is clamped to within min(max_step_rad, max_velocity_rad_s * dt_s) of its joint's
    reading and then to the joint's limits. The whole command is refused, and nothing sent, if any
    joint is unknown, any target or its reading is not a finite number, a reading lies more than one
    step outside the limits (the step to the nearest limit would be too big), or dt_s is not > 0:
    one bad value means the sender is broken, and moving only some joints would make a pose nobody
    asked for.
    """
    if not isinstance(targets, Mapping) or not isinstance(current, Mapping):
        return SafeCommand({}, ["targets and readings must be mappings of joint name to rad"])
    dt = _finite(dt_s)
    if dt is None or dt <= 0:
        return SafeCommand({}, [f"dt_s {dt_s!r} is not a finite time > 0 s"])
    step = min(limits.max_step_rad, limits.max_velocity_rad_s * dt)
    sent, rejected = {}, []
    for name, value in targets.items():
        if name not in limits.lower:
            rejected.append(f"unknown joint {name!r}")
            continue
        target, here = _finite(value), _finite(current.get(name))
        lower, upper = limits.lower[name], limits.upper[name]
        if target is None:
            rejected.append(f"{name}: target {value!r} is not a finite number")
        elif here is None:
            rejected.append(f"{name}: no finite reading to move from")
        elif here < lower - step or here > upper + step:
            rejected.append(f"{name}: reading {here:.4f} rad is more than one step ({step:.4f} rad) outside "
                            f"{lower:.4f}..{upper:.4f} rad")
        else:
            stepped = min(max(target, here - step), here + step)
            sent[name] = min(max(stepped, lower), upper)
    return SafeCommand({} if rejected else sent, rejected)


class OffsetCheck(NamedTuple):
    accepted: dict[str, float]  # offsets within bounds (rad): true angle = reading + offset
    rejected: list[str]  # one reason per refused joint


def check_offsets(offsets: Mapping[str, float], limits: SafetyLimits) -> OffsetCheck:
    """Split calibration offsets (rad) into those within max_offset_rad and the refused ones.

    Per joint: the caller decides whether to apply a partial set.
    """
    if not isinstance(offsets, Mapping):
        return OffsetCheck({}, ["offsets must be a mapping of joint name to rad"])
    accepted, rejected = {}, []
    for name, value in offsets.items():
        offset = _finite(value)
        if name not in limits.max_offset_rad:
            rejected.append(f"unknown joint {name!r}")
        elif offset is None:
            rejected.append(f"{name}: offset {value!r} is not a finite number")
        elif abs(offset) > limits.max_offset_rad[name]:
            rejected.append(f"{name}: offset {offset:.4f} rad exceeds +-{limits.max_offset_rad[name]:.4f} rad")
        else:
            accepted[name] = offset
    return OffsetCheck(accepted, rejected)


@dataclass
class Watchdog:
    """Says when to hold position: commands or estimates stopped arriving, or none came yet.

    Fed the arrival times of commands and estimates (s, one monotonic clock); asked at `now_s`.
    """

    command_stale_after_s: float
    estimate_stale_after_s: float  # inf: run without an estimator
    _last_command_s: float = field(default=-math.inf, init=False, repr=False)
    _last_estimate_s: float = field(default=-math.inf, init=False, repr=False)

    @classmethod
    def from_limits(cls, limits: SafetyLimits) -> "Watchdog":
        return cls(limits.command_stale_after_s, limits.estimate_stale_after_s)

    def command_received(self, t_s: float) -> None:
        self._last_command_s = max(self._last_command_s, _arrival(t_s))

    def estimate_received(self, t_s: float) -> None:
        self._last_estimate_s = max(self._last_estimate_s, _arrival(t_s))

    def hold_reasons(self, now_s: float) -> list[str]:
        """Why to hold at `now_s` (s); empty when commands may pass."""
        now = _finite(now_s)
        if now is None:
            return [f"time {now_s!r} is not a finite number"]
        reasons = []
        for what, last, stale_after in (("command", self._last_command_s, self.command_stale_after_s),
                                        ("estimate", self._last_estimate_s, self.estimate_stale_after_s)):
            if math.isinf(stale_after):
                continue
            if last == -math.inf:
                reasons.append(f"no {what} received yet")
            elif now < last:
                reasons.append(f"clock went back {last - now:.3f} s behind the last {what}")
            elif now - last > stale_after:
                reasons.append(f"last {what} is {now - last:.3f} s old (stale after {stale_after} s)")
        return reasons

    def should_hold(self, now_s: float) -> bool:
        return bool(self.hold_reasons(now_s))


def _finite(value) -> float | None:
    """A real, finite, non-boolean number as a float, else None."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return None
    try:
        out = float(value)
    except OverflowError:  # an int beyond float range
        return None
    return out if math.isfinite(out) else None


def _arrival(t_s: float) -> float:
    out = _finite(t_s)
    if out is None:
        raise ValueError(f"arrival time {t_s!r} is not a finite number of seconds")
    return out

"""What makes a real SO-100 or SO-101 hard to read: servo compliance, gear play, coarse encoders, bad calibration.

Each joint is a motor joint turned by the servo's position controller, then a backlash joint
between the motor and the link it carries (FACTS.md "Servos"). Angles are in radians:

- link angle: the link-side joint angle in the URDF convention, what the camera sees.
- motor angle: the motor side of the play; the link angle = motor angle + play angle, with
  the play angle within +-backlash.
- encoder reading: `reading = quantise(motor) - offset`, where `quantise` rounds to the
  nearest of `ticks_per_turn` ticks and `offset` is the true calibration offset. So
  `link = reading + offset + play + quantisation error`, the project's convention
  (true angle = reading + offset) up to the play and half a tick.
- command: a joint target in the encoder's calibrated frame, what a user sends; the motor is
  driven to `target + offset`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fidex_graph.synthetic.scenes import ARM_OFFSET_SIGMA_DEG, GRIPPER_OFFSET_MAX_RAD, TICKS_PER_TURN

BACKLASH_RANGE_DEG = (0.5, 1.0)  # free play either way, per joint: spec <= 0.5 deg, measured ~1 deg


class FaultError(ValueError):
    """Fault parameters that cannot describe an arm."""


@dataclass(frozen=True)
class ServoModel:
    """A Feetech STS3215 as the SO-101 simulation models it (FACTS.md "Servos"); same for every joint."""

    kp: float = 17.8  # position gain (N m / rad)
    damping: float = 0.6  # motor joint viscous damping (N m s / rad)
    frictionloss: float = 0.052  # motor joint dry friction (N m)
    armature: float = 0.028  # reflected rotor inertia (kg m^2)
    force_limit: float = 3.35  # the controller's torque saturates at +-this (N m)
    backlash_damping: float = 0.002  # viscous damping inside the play (N m s / rad), so a free link comes to rest
    backlash_frictionloss: float = 0.001  # dry friction inside the play (N m, assumed): an unloaded link stays put
    ticks_per_turn: int = TICKS_PER_TURN  # encoder resolution

    def __post_init__(self):
        if min(self.kp, self.armature, self.force_limit) <= 0:
            raise FaultError("kp, armature and force_limit must be positive")
        if min(self.damping, self.frictionloss, self.backlash_damping, self.backlash_frictionloss) < 0:
            raise FaultError("damping and friction must be >= 0")
        if self.ticks_per_turn < 1:
            raise FaultError("ticks_per_turn must be positive")

    @property
    def tick_rad(self) -> float:
        return 2.0 * np.pi / self.ticks_per_turn


@dataclass(frozen=True)
class ArmFaults:
    """Per-joint faults of one arm, in model joint order."""

    backlash_rad: np.ndarray = field(repr=False)  # (n,) half-width of the play: link - motor within +-this (rad)
    offsets_rad: np.ndarray = field(repr=False)  # (n,) true calibration offsets: true = reading + offset (rad)

    def __post_init__(self):
        backlash, offsets = np.asarray(self.backlash_rad, float), np.asarray(self.offsets_rad, float)
        if backlash.ndim != 1 or backlash.shape != offsets.shape:
            raise FaultError("backlash_rad and offsets_rad must be 1-D arrays of one length")
        if np.any(backlash < 0) or not np.all(np.isfinite(backlash)) or not np.all(np.isfinite(offsets)):
            raise FaultError("backlash_rad must be finite and >= 0, offsets_rad finite")
        object.__setattr__(self, "backlash_rad", backlash)
        object.__setattr__(self, "offsets_rad", offsets)

    @classmethod
    def none(cls, joint_count: int) -> "ArmFaults":
        """A rigid, perfectly calibrated arm (the servo's own compliance remains)."""
        return cls(np.zeros(joint_count), np.zeros(joint_count))

    @classmethod
    def sample(cls, rng: np.random.Generator, joint_names: tuple[str, ...], gripper_joint: str | None) -> "ArmFaults":
        """Play uniform in BACKLASH_RANGE_DEG per joint; offsets as fidex_graph.synthetic.scenes draws them:
        normal with ARM_OFFSET_SIGMA_DEG per arm joint, uniform within +-GRIPPER_OFFSET_MAX_RAD on
        `gripper_joint` (robot.toml's), where half-turn homing leaves it furthest off."""
        count = len(joint_names)
        backlash = np.radians(rng.uniform(*BACKLASH_RANGE_DEG, count))
        offsets = np.radians(rng.normal(0.0, ARM_OFFSET_SIGMA_DEG, count))
        for i, name in enumerate(joint_names):
            if name == gripper_joint:
                offsets[i] = rng.uniform(-GRIPPER_OFFSET_MAX_RAD, GRIPPER_OFFSET_MAX_RAD)
        return cls(backlash, offsets)


def quantise(angle: np.ndarray, servo: ServoModel) -> np.ndarray:
    """Angles (rad) rounded to the nearest encoder tick."""
    return np.round(np.asarray(angle) / servo.tick_rad) * servo.tick_rad


def encoder_readings(motor: np.ndarray, offsets: np.ndarray, servo: ServoModel) -> np.ndarray:
    """What the encoders report (rad) at motor angles (rad): quantise(motor) - offset."""
    return quantise(motor, servo) - offsets

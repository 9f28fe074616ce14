"""The arm as the actuator process sees it: a small device interface every backend implements.

Angles are in radians in the encoders' *calibrated* frame: a reading r of a joint whose true
(link-side, URDF-convention) angle is q satisfies q = r + offset, where offset is that joint's
calibration offset, the quantity fidex estimates. Targets are in the same frame, so a perfectly
calibrated arm (offset 0) goes where it is told. Dicts are keyed by the URDF joint names.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Mapping


class DeviceError(RuntimeError):
    """The device cannot do what was asked (not connected, a bus fault, a refused request)."""


class ArmDevice(abc.ABC):
    """An arm behind connect / read / send / disconnect; use it as a context manager.

    Backends do not apply fidex's safety envelope (fidex.service.actuator.safety does, before `send`);
    they only clamp to what the hardware itself accepts and report what they actually sent.
    """

    joint_names: tuple[str, ...]  # the joints this device reads and drives, in URDF order

    @abc.abstractmethod
    def connect(self) -> None:
        """Open the device and make it hold its present position."""

    @abc.abstractmethod
    def read(self) -> dict[str, float]:
        """Encoder readings of every joint (rad, calibrated frame: true angle = reading + offset)."""

    @abc.abstractmethod
    def send(self, targets: Mapping[str, float]) -> dict[str, float]:
        """Drive the named joints to `targets` (rad, calibrated frame); the others keep their goals.

        Returns the targets as sent (rad, calibrated frame), after the device's own clamping.
        Raises ValueError for a joint the device does not have or a target that is not finite.
        """

    @abc.abstractmethod
    def disconnect(self) -> None:
        """Release the device. Safe to call when not connected."""

    def __enter__(self) -> "ArmDevice":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()


def checked_targets(targets: Mapping[str, float], joint_names: tuple[str, ...]) -> dict[str, float]:
    """`targets` as plain floats, or ValueError naming unknown joints or non-finite targets."""
    unknown = [name for name in targets if name not in joint_names]
    if unknown:
        raise ValueError(f"no joints named {unknown} (the arm has {', '.join(joint_names)})")
    out = {name: float(value) for name, value in targets.items()}
    bad = [name for name, value in out.items() if not math.isfinite(value)]
    if bad:
        raise ValueError(f"targets for {bad} are not finite")
    return out

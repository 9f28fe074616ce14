"""A simulated arm driven as `fidex move` and the calibration sweep drive a real one, in simulated time.

fidex.service.move_client.ZenohArm streams a setpoint ramped toward the goal at RAMP_SPEED_RAD_S,
STREAM_RATE_HZ ticks a second; the actuator hands each tick to the servos. `RampedArm` does the
same to a SimWorld without Zenoh or wall-clock time: the setpoint stepped toward the goal once a
tick, the physics advanced a tick between, then settled. It is a fidex.service.control.Plant and
a fidex.service.sweep.SweepArm.
"""

from __future__ import annotations

import numpy as np

from fidex.service.move_client import RAMP_SPEED_RAD_S, STREAM_RATE_HZ, ramp_toward
from fidex.service.sim.world import SimWorld

CAMERA_PERIOD_S = 0.1  # `look`'s frames come at a 10 fps camera's pace


class RampedArm:
    def __init__(self, world: SimWorld, rate_hz: float = STREAM_RATE_HZ, speed_rad_s: float = RAMP_SPEED_RAD_S):
        self.world = world
        self._period, self._step = 1.0 / rate_hz, speed_rad_s / rate_hz
        self._setpoint = world.encoder_readings()
        self._goal = dict(self._setpoint)

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        """Set the goal (rad, reading frame) of the named joints; the ramp starts at settle()."""
        self._goal.update({name: float(value) for name, value in targets.items()})
        return dict(targets)

    def settle(self, max_seconds: float = 3.0) -> bool:
        """Ramp the setpoint to the goal, then let the world come to rest (SimWorld.settle)."""
        while self._setpoint != self._goal:
            self._setpoint = ramp_toward(self._setpoint, self._goal, self._step)
            self.world.command(self._setpoint)
            self.world.step(self._period)
        return self.world.settle(max_seconds)

    def reading(self) -> dict[str, float]:
        return self.world.encoder_readings()

    def look(self, count: int) -> list[tuple[np.ndarray, float]]:
        """`count` frames (BGR image, simulated stamp s), CAMERA_PERIOD_S apart, the arm held."""
        frames = []
        for _ in range(count):
            self.world.step(CAMERA_PERIOD_S)
            frames.append((self.world.render(), self.world.time))
        return frames

"""Moving the arm to a target with fidex in the loop: calibrate, then delta refinement.

Two frames of joint angles (rad, dicts keyed by joint name), as in fidex.service.actuator.device:

- command frame: the encoders' calibrated frame, what a plant's `command` takes. The link
  lands at command + true offset, up to gear play, sag and the servo's compliance.
- link frame: true link-side angles (URDF convention), what a target means and what an
  estimate from an image reports.

The loop: send c0 = target - estimated offsets, settle, estimate the link angles θ*, send
c_{k+1} = c_k - (θ* - target), repeat while some observed joint is off by `tolerance_rad` or
more, for at most `max_corrections` corrections. Whatever error remains after calibration
(offset error, sag, the play) enters the next command with the opposite sign.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fidex_graph.solve.estimator import FAILED, FrameEstimate


class Plant(Protocol):
    """What the loop drives: SimWorld, or a thin wrapper around a real arm."""

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        """Drive the named joints (rad, command frame); returns the targets as taken, after clamping."""

    def settle(self) -> object:
        """Wait until the arm is at rest."""


@dataclass(frozen=True)
class ControlStep:
    command: dict[str, float]  # rad, command frame, as the plant took it
    observed: dict[str, float]  # rad, link frame: the estimate's angles of the joints it observes
    errors: dict[str, float]  # rad, observed - target, per observed joint

    @property
    def max_error_rad(self) -> float:
        """Largest |error| over the observed joints; inf when the estimate observed none."""
        return max((abs(e) for e in self.errors.values()), default=float("inf"))


@dataclass(frozen=True)
class MoveResult:
    steps: list[ControlStep]  # steps[0] is the calibrated move, each later one a correction
    converged: bool  # the last step's observed joints are all within tolerance

    @property
    def max_errors_rad(self) -> list[float]:
        return [step.max_error_rad for step in self.steps]

    @property
    def final_command(self) -> dict[str, float]:
        return self.steps[-1].command


def calibrated_command(target: Mapping[str, float], offsets: Mapping[str, float]) -> dict[str, float]:
    """c0 (rad, command frame) for `target` (rad, link frame): target - offset; a joint without an
    offset estimate is sent as is."""
    return {name: float(angle - offsets.get(name, 0.0)) for name, angle in target.items()}


def delta_refinement_step(command: Mapping[str, float], target: Mapping[str, float],
                          observed: Mapping[str, float]) -> dict[str, float]:
    """c_{k+1} = c_k - (θ* - target) (rad, command frame) for the joints in both `target` and
    `observed` (θ*, rad, link frame); every other joint of `command` keeps c_k."""
    return {name: float(c - (observed[name] - target[name])) if name in observed and name in target else float(c)
            for name, c in command.items()}


def observed_joints(estimate: FrameEstimate) -> dict[str, float]:
    """The estimate's joint angles (rad) that the image constrains: none when it failed, and
    not the joints it reports as unobserved (those only echo the encoders)."""
    if estimate.status == FAILED:
        return {}
    return {name: angle for name, angle in estimate.joints.items() if name not in estimate.unobserved_joints}


APPROACH_RAD = np.radians(3.0)  # more than the play both ways (<= 2 x 1 deg) plus the servo's deadband


def approach_point(command: Mapping[str, float], approach_rad: float) -> dict[str, float]:
    """Where a move to `command` (rad) starts so that every joint arrives moving up: approach_rad below."""
    return {name: float(angle - approach_rad) for name, angle in command.items()}


def move(plant: Plant, capture: Callable[[], np.ndarray], estimate: Callable[[np.ndarray], FrameEstimate],
         target: Mapping[str, float], offsets: Mapping[str, float], *, tolerance_rad: float = np.radians(0.2),
         max_corrections: int = 3, approach_rad: float = APPROACH_RAD) -> MoveResult:
    """Bring the arm to `target` (rad, link frame) with offsets (rad, true = reading + offset) from a
    calibration image, then up to `max_corrections` delta-refinement steps, each command reached
    from `approach_rad` below (0: straight, the paper's loop).

    `capture` returns an image of the arm at rest (called once per step, after the final settle)
    and `estimate` turns it into a FrameEstimate (warm-started from the encoders, if the caller
    has them). The loop stops early once every observed joint is within `tolerance_rad`, and when
    an estimate observes no joint.
    """
    if max_corrections < 0:
        raise ValueError("max_corrections must be >= 0")
    if tolerance_rad <= 0:
        raise ValueError("tolerance_rad must be positive")
    if approach_rad < 0:
        raise ValueError("approach_rad must be >= 0")
    steps = []
    command = calibrated_command(target, offsets)
    while True:
        if approach_rad > 0:
            plant.command(approach_point(command, approach_rad))
            plant.settle()
        command = plant.command(command)
        plant.settle()
        observed = {name: angle for name, angle in observed_joints(estimate(capture())).items() if name in target}
        step = ControlStep(command, observed, {name: observed[name] - target[name] for name in observed})
        steps.append(step)
        done = step.max_error_rad < tolerance_rad
        if done or not observed or len(steps) > max_corrections:
            return MoveResult(steps, done)
        command = delta_refinement_step(command, target, observed)

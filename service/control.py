"""Moving the arm to a target with fidex: through the calibration alone, then delta refinement.

Joint angles are rad, in dicts keyed by joint name, in one of two frames:

- link frame: true link-side angles (URDF convention), what a target means and what an
  estimate from an image reports;
- reading frame: the encoders' calibrated readings, which is also what a plant's `command`
  takes. The reading model (fidex_graph.graph.reading_model) ties the two:
  angle = reading + offset - play * side.

A position servo without integral action (the STS3215 under LeRobot's gains) rests short of its
command under load, by ~0.04 rad on a loaded SO-100 joint, and the motor-side encoder reads where
it rests. So a move is aimed at a *reading*, not a command:

1. the goal g = target - offset + play * side (`reading_goal`), with `side` the stop the link will
   rest on at the target as the calibration counts sides (`resting_sides`): gravity's for the
   joints whose calibration took gravity's sides (the sweep's batch judges that from the readings,
   reading_model.held_by_gravity), the motion's for the others: every move arrives from below;
2. `hold`: every command is reached from `approach_rad` below (the friction's deadband then always
   leaves the motor short the same way), the reading compared with g and the command moved by the
   difference, up to `holds` times, until every reading is within a tick of its goal. That takes
   out the sag and the deadband without the camera.

Delta refinement (`move`) then looks: θ* from the image at rest, g_{k+1} = g_k - (θ* - target),
held the same way, while some observed joint is off by `tolerance_rad` or more, for at most
`max_corrections` corrections. Whatever the calibration left (offset error, the play's side)
enters the next goal with the opposite sign.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from fidex_graph.graph.reading_model import gravity_sides
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.solve.estimator import FAILED, FrameEstimate
from fidex.service.excitation import APPROACH_RAD

HOLDS = 4  # reading-to-goal corrections per move: the first takes out the sag, the rest what it left
HOLD_TOLERANCE_RAD = 2 * np.pi / 4096  # one STS3215 tick: a reading cannot come closer than that
# A shortfall beyond this is no sag (~0.04 rad under full load) but a joint held back, by an obstacle
# or the actuator's envelope: pushing its command further would only press harder.
HOLD_LIMIT_RAD = 0.1


class Plant(Protocol):
    """What the loop drives: fidex.service.move_client.ZenohArm, or a simulated arm (service/sim)."""

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        """Drive the named joints (rad, reading frame); returns the targets as taken, after clamping."""

    def settle(self) -> object:
        """Wait until the arm is at rest."""

    def reading(self) -> dict[str, float]:
        """The encoders' latest readings (rad, reading frame)."""


@dataclass(frozen=True)
class ControlStep:
    goal: dict[str, float]  # rad, reading frame: what the step aimed the readings at
    command: dict[str, float]  # rad, reading frame: the last command, as the plant took it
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


def resting_sides(model: RobotModel, target: Mapping[str, float], gravity_sided: Collection[str] = ()
                  ) -> dict[str, float]:
    """The side of the play each joint's link will rest on at `target` (rad, link frame), as the
    calibration counts it: for the joints it took as `gravity_sided`, gravity's at the target
    (reading_model.gravity_sides, the base upright; 0, the play's middle, where gravity tells
    none), for the others the motion's, +1: every move arrives from below. Gravity needs the whole
    pose: `target` must name every joint of the model when `gravity_sided` names any."""
    sides = {name: 1.0 for name in model.joint_names}
    if gravity_sided:
        gravity = gravity_sides(model, np.array([target[name] for name in model.joint_names], float)[None])[0]
        sides.update({name: float(gravity[j]) for j, name in enumerate(model.joint_names) if name in gravity_sided})
    return sides


def reading_goal(target: Mapping[str, float], offsets: Mapping[str, float], play: Mapping[str, float] | None = None,
                 sides: Mapping[str, float] | None = None) -> dict[str, float]:
    """The readings (rad) that put each joint's link at `target` (rad, link frame): target - offset +
    play * side. A joint without an offset, a play or a side is taken at 0 for it."""
    play, sides = play or {}, sides or {}
    return {name: float(angle - offsets.get(name, 0.0) + play.get(name, 0.0) * sides.get(name, 0.0))
            for name, angle in target.items()}


def calibrated_goal(model: RobotModel, target: Mapping[str, float], offsets: Mapping[str, float],
                    play: Mapping[str, float] | None = None, gravity_sided: Collection[str] = ()) -> dict[str, float]:
    """reading_goal for `target` (rad, link frame) with a calibration's offsets and play (rad), the play
    on the side it will rest on there (resting_sides)."""
    return reading_goal(target, offsets, play, resting_sides(model, target, gravity_sided) if play else None)


def approach_point(command: Mapping[str, float], approach_rad: float) -> dict[str, float]:
    """Where a move to `command` (rad) starts so that every joint arrives moving up: approach_rad below."""
    return {name: float(angle - approach_rad) for name, angle in command.items()}


def hold(plant: Plant, goal: Mapping[str, float], *, approach_rad: float = APPROACH_RAD,
         holds: int = HOLDS) -> dict[str, float]:
    """Bring the readings of `goal`'s joints to `goal` (rad): command it, each time from approach_rad
    below, then add the readings' shortfall to the command, up to `holds` times, until every reading
    is within HOLD_TOLERANCE_RAD (a joint short by more than HOLD_LIMIT_RAD keeps its command).
    Returns the last command as the plant took it."""
    command = dict(goal)
    for attempt in range(holds + 1):
        if approach_rad > 0:
            plant.command(approach_point(command, approach_rad))
            plant.settle()
        taken = plant.command(command)
        plant.settle()
        if attempt == holds:
            break
        reading = plant.reading()
        shortfall = {name: goal[name] - reading[name] for name in goal}
        shortfall = {name: error if abs(error) <= HOLD_LIMIT_RAD else 0.0 for name, error in shortfall.items()}
        if max(map(abs, shortfall.values()), default=0.0) < HOLD_TOLERANCE_RAD:
            break
        command = {name: command[name] + shortfall[name] for name in goal}
    return taken


def delta_refinement_step(goal: Mapping[str, float], target: Mapping[str, float],
                          observed: Mapping[str, float]) -> dict[str, float]:
    """g_{k+1} = g_k - (θ* - target) (rad, reading frame) for the joints in both `target` and
    `observed` (θ*, rad, link frame); every other joint of `goal` keeps g_k."""
    return {name: float(g - (observed[name] - target[name])) if name in observed and name in target else float(g)
            for name, g in goal.items()}


def observed_joints(estimate: FrameEstimate) -> dict[str, float]:
    """The estimate's joint angles (rad) that the image constrains: none when it failed, and
    not the joints it reports as unobserved (those only echo the encoders)."""
    if estimate.status == FAILED:
        return {}
    return {name: angle for name, angle in estimate.joints.items() if name not in estimate.unobserved_joints}


def move(plant: Plant, capture: Callable[[], np.ndarray], estimate: Callable[[np.ndarray], FrameEstimate],
         target: Mapping[str, float], goal: Mapping[str, float], *, tolerance_rad: float = np.radians(0.2),
         max_corrections: int = 3, approach_rad: float = APPROACH_RAD, holds: int = HOLDS) -> MoveResult:
    """Bring the arm to `target` (rad, link frame) from `goal`, the readings the calibration puts
    there (`reading_goal`), held as `hold` holds them, then up to `max_corrections` delta-refinement
    steps (`approach_rad` 0 and `holds` 0: the paper's straight loop).

    `capture` returns an image of the arm at rest (called once per step, after the final settle)
    and `estimate` turns it into a FrameEstimate (warm-started from the encoders, if the caller
    has them). The loop stops early once every observed joint is within `tolerance_rad`, and when
    an estimate observes no joint.
    """
    if max_corrections < 0 or holds < 0:
        raise ValueError("max_corrections and holds must be >= 0")
    if tolerance_rad <= 0:
        raise ValueError("tolerance_rad must be positive")
    if approach_rad < 0:
        raise ValueError("approach_rad must be >= 0")
    steps = []
    goal = dict(goal)
    while True:
        command = hold(plant, goal, approach_rad=approach_rad, holds=holds)
        observed = {name: angle for name, angle in observed_joints(estimate(capture())).items() if name in target}
        step = ControlStep(goal, command, observed, {name: observed[name] - target[name] for name in observed})
        steps.append(step)
        done = step.max_error_rad < tolerance_rad
        if done or not observed or len(steps) > max_corrections:
            return MoveResult(steps, done)
        goal = delta_refinement_step(goal, target, observed)

"""A planned grasp (fidex_graph.model.grasp_plan) carried out through a control.Plant with a calibration.

The arm is moved as fidex.service.control moves it, each pose turned into the readings the
calibration puts there (control.reading_goal) and held there against the servos' sag (control.hold):

1. open: the jaw alone, to the plan's open angle;
2. pre-grasp: above the object, approached from below as every `fidex move` is;
3. descend: straight down onto the grasp pose, with no approach from below, which would swing the
   open fingers through the object or the table; the play is therefore counted on the side each
   joint arrives from (`motion_sides`). With refinement, delta refinement (control.move) follows,
   each correction straight as well;
4. close: the jaw commanded to the plan's squeeze angle; it stalls on the object, which control.hold
   recognises as a joint held back (HOLD_LIMIT_RAD) and leaves pressing;
5. lift: straight up to the lift pose, the jaw still pressing.

Angles are rad: plan poses link-side, goals and readings in the readings' frame (control's docstring).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from fidex_graph.model.grasp_plan import GraspPlan
from fidex_graph.model.robots import Robot
from fidex_graph.solve.estimator import FrameEstimate
from fidex.service.actuator.safety import SafetyLimits
from fidex.service.control import HOLD_LIMIT_RAD, MoveResult, Plant, hold, move, reading_goal
from fidex.service.excitation import APPROACH_RAD

# A grasp succeeded when the object stands LIFTED_M or more above where it stood, HOLD_S after the
# lift (the paper's criterion; `fidex bench --grasp` and `fidex demo` judge by it).
LIFTED_M = 0.03
HOLD_S = 2.0


@dataclass(frozen=True)
class Calibration:
    offsets: Mapping[str, float]  # rad: true angle = reading + offset - play * side
    play: Mapping[str, float] | None  # rad, the gears' play; None: not modelled


@dataclass(frozen=True)
class Refinement:
    """Delta refinement at the grasp pose, before the jaw closes."""

    capture: Callable[[], object]  # a moment (or image) of the arm at rest, as control.move takes it
    estimate: Callable[[object], FrameEstimate]
    tolerance_rad: float
    max_corrections: int


@dataclass(frozen=True)
class GraspOutcome:
    goals: dict[str, dict[str, float]]  # rad, reading frame: the goal each step aimed at, by step name
    readings: dict[str, float]  # rad, reading frame: the encoders after the lift
    refinement: MoveResult | None  # the refinement's steps; None without one
    jaw_short_rad: float  # how far the jaw's reading stopped short of its squeeze goal after the lift

    @property
    def holding(self) -> bool:
        """The jaw stopped short by more than a loaded servo's sag: something is between the fingers."""
        return self.jaw_short_rad > HOLD_LIMIT_RAD


def motion_sides(previous: Mapping[str, float], target: Mapping[str, float]) -> dict[str, float]:
    """The side each joint's play rests on after a straight move from `previous` to `target` (rad):
    +1 moving up, -1 moving down, 0 for a joint that does not move (the play's middle)."""
    return {name: float(np.sign(angle - previous[name])) for name, angle in target.items()}


def carry_out(plant: Plant, plan: GraspPlan, joint_names: tuple[str, ...], jaw: str,
              calibrations: Callable[[], Calibration], refinement: Refinement | None = None,
              say: Callable[[str], None] = lambda line: None,
              before_closing: Callable[[], None] = lambda: None) -> GraspOutcome:
    """Open, pre-grasp, descend (and refine), close, lift, through `plant`; `say` hears each step,
    `before_closing` is called at the grasp pose (refined, if refining) before the jaw closes.

    `calibrations` is asked twice: before the arm moves, and again above the object, where the
    camera has seen the arm move and the answer may rest on more (a fresh estimator's first
    calibration can rest on the priors alone); the jaw and the pre-grasp are then held again with
    the second answer, which the rest of the grasp uses."""
    poses = {name: dict(zip(joint_names, angles.tolist())) for name, angles in plan.poses().items()}
    arm = [name for name in joint_names if name != jaw]

    def of_arm(pose: str) -> dict[str, float]:
        return {name: poses[pose][name] for name in arm}

    def straight(pose: str, previous: str) -> dict[str, float]:
        return reading_goal(of_arm(pose), offsets, play, motion_sides(of_arm(previous), of_arm(pose)))

    goals: dict[str, dict[str, float]] = {}
    for attempt in range(2):
        calibration = calibrations()
        offsets, play = calibration.offsets, calibration.play
        goals["open"] = reading_goal({jaw: poses["grasp"][jaw]}, offsets)
        say(f"opening the jaw to {poses['grasp'][jaw]:.2f} rad")
        hold(plant, goals["open"])
        # approached from below, as control.hold approaches: every joint's play on the rising side
        goals["pre_grasp"] = reading_goal(of_arm("pre_grasp"), offsets, play, dict.fromkeys(arm, 1.0))
        say("moving above the object" if attempt == 0 else "holding above it with the new calibration")
        hold(plant, goals["pre_grasp"])
    planned = goals["grasp"] = straight("grasp", "pre_grasp")
    say("descending onto it")
    result = None
    if refinement is None:
        hold(plant, goals["grasp"], approach_rad=0.0)
    else:
        result = move(plant, refinement.capture, refinement.estimate, of_arm("grasp"), goals["grasp"],
                      tolerance_rad=refinement.tolerance_rad, max_corrections=refinement.max_corrections,
                      approach_rad=0.0)
        goals["grasp"] = result.steps[-1].goal
        for index, step in enumerate(result.steps):
            say(f"{'at the grasp' if index == 0 else f'correction {index}'}: observed - planned "
                + ", ".join(f"{name} {np.degrees(error):+.2f}" for name, error in step.errors.items()) + " deg")
    before_closing()
    goals["close"] = reading_goal({jaw: poses["lift"][jaw]}, offsets)
    say(f"closing the jaw toward {poses['lift'][jaw]:.2f} rad")
    hold(plant, goals["close"], approach_rad=0.0)
    # the lift keeps whatever the refinement corrected at the grasp: the same error is there 5 cm up
    goals["lift"] = {name: value + goals["grasp"][name] - planned[name]
                     for name, value in straight("lift", "grasp").items()}
    say("lifting")
    hold(plant, goals["lift"], approach_rad=0.0)
    readings = plant.reading()
    return GraspOutcome(goals, readings, result, float(readings[jaw] - goals["close"][jaw]))


# The plan keeps this far inside the actuator's limits: room for control.hold's approach from below
# at the pre-grasp, and for the play and the refinement's corrections at the other poses.
ENVELOPE_MARGIN_RAD = APPROACH_RAD


def planning_bounds(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) rad, link frame, in RobotModel joint order: the actuator's envelope
    (SafetyLimits.from_robot) narrowed by ENVELOPE_MARGIN_RAD on each side."""
    limits = SafetyLimits.from_robot(robot)
    names = robot.model.joint_names
    return (np.array([limits.lower[name] for name in names]) + ENVELOPE_MARGIN_RAD,
            np.array([limits.upper[name] for name in names]) - ENVELOPE_MARGIN_RAD)

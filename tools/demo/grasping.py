"""The demo's last act: the object on the table picked up as `fidex grasp NAME --refine` picks it
up (the same function, through the same services), judged by the world's truth as `fidex bench
--grasp` judges a grasp (fidex.service.grasp.LIFTED_M, HOLD_S)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass

import zenoh

from fidex_graph.model.grasp_plan import UnreachableGraspError
from fidex_graph.model.grasping import GraspError
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.robots import Robot
from fidex.service.grasp import HOLD_S, LIFTED_M
from fidex.service.move_client import MoveError, StateWatch, ZenohArm
from fidex.tools.demo.run import CORRECTIONS, TOLERANCE_RAD, Observer
from fidex.tools.grasp_command import grasp

GRASP_WAIT_S = 20.0  # for the object, a calibration covering every joint, readings and states
HOLD_POLL_S = 0.1


@dataclass(frozen=True)
class GraspResult:
    object: str
    success: bool  # lifted LIFTED_M or more and still there HOLD_S later
    lifted_mm: float | None  # the object's rise HOLD_S after the lift (truth); None: no grasp carried out
    holding: bool  # the jaw stopped on something (what `fidex grasp` reads from the servo)
    corrections: int  # delta refinement's, at the grasp pose
    seconds: float
    reason: str | None  # why no grasp was carried out (not seen, out of reach), else None

    def as_json(self) -> dict:
        return asdict(self)

    def line(self) -> str:
        if self.reason is not None:
            return f"grasp of the {self.object}: not carried out ({self.reason})"
        verdict = "lifted and held" if self.success else "failed"
        return (f"grasp of the {self.object}: {verdict}, {self.lifted_mm:.1f} mm up {HOLD_S:g} s after the lift "
                f"({self.corrections} correction{'s' if self.corrections != 1 else ''}, {self.seconds:.0f} s)")


def grasp_object(session: zenoh.Session, arm: ZenohArm, watch: StateWatch, observer: Observer, robot: Robot,
                 spec: ObjectSpec, check: Callable[[], None], say: Callable[[str], None]) -> GraspResult:
    """One grasp of `spec`'s object with delta refinement before the jaw closes, scored by the truth."""
    check()
    started = time.monotonic()
    before = _height(observer, spec.name)
    try:
        _, _, _, outcome = grasp(session, arm, watch, robot, spec, say, timeout_s=GRASP_WAIT_S,
                                 refine=(TOLERANCE_RAD, CORRECTIONS))
    except (UnreachableGraspError, GraspError, MoveError) as err:
        return GraspResult(spec.name, False, None, False, 0, time.monotonic() - started, str(err))
    held_until = time.monotonic() + HOLD_S
    while time.monotonic() < held_until:
        check()
        time.sleep(HOLD_POLL_S)
    lifted = _height(observer, spec.name) - before
    corrections = len(outcome.refinement.steps) - 1 if outcome.refinement is not None else 0
    return GraspResult(spec.name, bool(lifted >= LIFTED_M), lifted * 1000, bool(outcome.holding), corrections,
                       time.monotonic() - started, None)


def _height(observer: Observer, name: str) -> float:
    """The object's true height in the base frame (m)."""
    return float(observer.truth().base_T_object[name][2, 3])

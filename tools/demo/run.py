"""The demo's sequence: each target reached three ways through the running services, scored
against the simulated world's truth.

- naive: the target sent as it is, trusting the encoders' calibration;
- calibrated: the readings the estimator's offsets and play put at the target, approached from
  below and held there (fidex.service.control.calibrated_goal, hold);
- calibrated + delta: the same move, then delta refinement (fidex.service.control.move) until every
  observed joint is within TOLERANCE_RAD or CORRECTIONS corrections are spent.

Every way leaves from the start pose, so the gears' play starts alike. The arm moves through
fidex.service.move_client.ZenohArm, exactly as `fidex move` drives it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import zenoh

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.model.robots import Robot
from fidex.service import protocol
from fidex.service.control import calibrated_goal, move
from fidex.service.move_client import StateWatch, ZenohArm, drop_once
from fidex.service.protocol import ProtocolError, SimTruthMessage, StateMessage
from fidex.tools.bench.metrics import end_effector_error
from fidex.tools.demo.overlay import overlay

WAYS = ("naive", "calibrated", "calibrated + delta")
CORRECTIONS = 3
TOLERANCE_RAD = np.radians(0.1)
WAIT_S = 10.0  # for a frame, a state or the truth before the demo gives up


class DemoError(RuntimeError):
    """The services did not answer as the demo needs."""


class DemoStopped(Exception):
    """Time is up or the user interrupted: the results so far stand."""


@dataclass(frozen=True)
class Outcome:
    """One target reached one way: the true final pose against the target."""

    target: int  # from 1
    way: str
    ee_trans_mm: float
    ee_rot_deg: float
    joint_errors_deg: dict[str, float]  # true - target, by joint
    corrections: int  # delta-refinement steps taken
    image: np.ndarray  # the camera's view at rest, with the target and the estimate drawn

    @property
    def max_joint_deg(self) -> float:
        """The largest |true - target| over every joint, the jaw's included."""
        return max(abs(e) for e in self.joint_errors_deg.values())


class Observer:
    """The demo's own view of the network: the latest frame and state, and the world's truth."""

    def __init__(self, session: zenoh.Session, robot: str):
        self._session, self._robot = session, robot
        self._arrived = threading.Condition()
        self._frame: tuple[float, np.ndarray] | None = None  # (capture stamp, BGR)
        self._state: StateMessage | None = None
        self._entities = [session.declare_subscriber(protocol.camera_image_key(robot), self._on_frame),
                          session.declare_subscriber(protocol.state_key(robot), self._on_state)]

    def _on_frame(self, sample: zenoh.Sample) -> None:
        try:
            header, image = protocol.received_frame(sample)
        except ProtocolError:
            return
        with self._arrived:
            self._frame = (header.stamp, image)
            self._arrived.notify_all()

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            state = StateMessage.from_json(sample.payload.to_bytes())
        except ProtocolError as err:
            drop_once(protocol.state_key(self._robot), err)
            return
        with self._arrived:
            self._state = state
            self._arrived.notify_all()

    def frame_after(self, stamp: float) -> np.ndarray:
        """The first frame captured after `stamp` (UNIX s)."""
        with self._arrived:
            if not self._arrived.wait_for(lambda: self._frame is not None and self._frame[0] > stamp, WAIT_S):
                raise DemoError(f"no camera frame on {protocol.camera_image_key(self._robot)} for {WAIT_S:g} s")
            return self._frame[1]

    def state_after(self, stamp: float) -> StateMessage:
        """The first state stamped after `stamp` (UNIX s)."""
        with self._arrived:
            if not self._arrived.wait_for(lambda: self._state is not None and self._state.stamp > stamp, WAIT_S):
                raise DemoError(f"no state on {protocol.state_key(self._robot)} for {WAIT_S:g} s")
            return self._state

    def truth(self) -> SimTruthMessage:
        replies = [r.ok for r in self._session.get(protocol.sim_truth_key(self._robot), timeout=WAIT_S)
                   if r.ok is not None]
        if not replies:
            raise DemoError(f"the simulated world did not answer on {protocol.sim_truth_key(self._robot)}")
        return SimTruthMessage.from_json(replies[0].payload.to_bytes())

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


@dataclass
class _Look:
    """What the arm looked like at rest: the truth and the camera's view with both skeletons."""

    joints: np.ndarray  # rad, true
    image: np.ndarray


class DemoRun:
    """Targets reached every way of WAYS, one Outcome each (and one per correction on the way,
    reported but not kept); `check` is called between steps and raises DemoStopped (or anything
    else) to end the run."""

    def __init__(self, robot: Robot, arm: ZenohArm, watch: StateWatch, observer: Observer, camera: CameraIntrinsics,
                 check: Callable[[], None]):
        self.robot, self._arm, self._watch, self._observer = robot, arm, watch, observer
        self._camera, self._check = camera, check

    def reach(self, index: int, target: np.ndarray, start_command: dict[str, float], offsets: dict[str, float],
              play: dict[str, float] | None, report: Callable[[Outcome], None], outcomes: list[Outcome]) -> None:
        """Reach `target` every way, appending each Outcome to `outcomes` as it comes: a run
        stopped halfway keeps the ways already done."""
        names = self.robot.model.joint_names
        goal = dict(zip(names, target.tolist()))

        self._go(start_command)
        self._go(goal)
        look = self._at_rest(target, "naive")
        outcomes.append(self._outcome(index, "naive", target, look, 0))
        report(outcomes[-1])

        self._go(start_command)
        looks: list[_Look] = []

        def capture() -> float:  # once per step, at rest: the truth and the picture too, reported as they come
            step = len(looks)
            looks.append(self._at_rest(target, "calibrated" if step == 0 else f"delta {step}"))
            if step == 0:
                outcomes.append(self._outcome(index, "calibrated", target, looks[0], 0))
                report(outcomes[-1])
            else:  # progress only: the run keeps the last one
                report(self._outcome(index, f"correction {step}", target, looks[-1], step))
            return self._watch.capture()

        result = move(self._arm, capture, self._watch.estimate, goal,
                      calibrated_goal(self.robot.model, goal, offsets, play),
                      tolerance_rad=TOLERANCE_RAD, max_corrections=CORRECTIONS)
        outcomes.append(self._outcome(index, "calibrated + delta", target, looks[-1], len(result.steps) - 1))
        report(outcomes[-1])

    def _go(self, command: dict[str, float]) -> None:
        self._check()
        self._arm.command(command)
        self._arm.settle()

    def _at_rest(self, target: np.ndarray, label: str) -> _Look:
        """The truth and the picture of the arm, settled by the caller."""
        self._check()
        rested = time.time()
        truth = self._observer.truth()
        state = self._observer.state_after(rested)
        estimate = np.array([state.joints[n] for n in self.robot.model.joint_names]) if state.joints else None
        joints = np.array([truth.joints[n] for n in self.robot.model.joint_names])
        ee_mm, _ = end_effector_error(self.robot, target, joints)
        image = overlay(self._observer.frame_after(rested), self.robot, self._camera, truth.base_T_camera,
                        target, estimate, f"{label}: end effector {ee_mm:.1f} mm from the target")
        return _Look(joints, image)

    def _outcome(self, index: int, way: str, target: np.ndarray, look: _Look, corrections: int) -> Outcome:
        ee_mm, ee_deg = end_effector_error(self.robot, target, look.joints)
        errors = dict(zip(self.robot.model.joint_names, np.degrees(look.joints - target).tolist()))
        return Outcome(index, way, ee_mm, ee_deg, errors, corrections, look.image)


def summary_rows(outcomes: list[Outcome]) -> list[dict]:
    """One row per way of WAYS that has outcomes: medians over targets, mean corrections."""
    rows = []
    for way in WAYS:
        mine = [o for o in outcomes if o.way == way]
        if mine:
            rows.append({"way": way, "targets": len(mine),
                         **{key: float(np.median([getattr(o, key) for o in mine]))
                            for key in ("ee_trans_mm", "ee_rot_deg", "max_joint_deg")},
                         "corrections": float(np.mean([o.corrections for o in mine]))})
    return rows

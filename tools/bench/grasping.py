"""The grasp table of `fidex bench --grasp N`: the paper's puck experiment, in the simulation.

Each of N seeded worlds (its own offsets and gear play) stands the puck at a placement in view
and within a top-down grasp's reach (fidex.service.sim.placement). One image at the start pose
locates the puck (slid onto the table along the sight, as `fidex grasp` does) and gives the
single-image calibration; one plan (fidex_graph.model.grasp_plan) serves every method, so the
methods differ only in the calibration that turns the plan into readings. Each method grasps
from the same start, the puck put back where it stood, through fidex.service.grasp.carry_out on a
RampedArm (as `fidex grasp` drives the actuator):

- naive: no calibration, the readings taken as the angles;
- middle_pose: LeRobot's manual calibration, simulated as the control table does
  (control.middle_pose_offsets, MIDDLE_POSE_SIGMA_DEG by eye);
- single_image: the offsets of the joints the start image observes;
- ours: the calibration sweep's offsets and play (control.sweep_calibration: the start's frames, then
  the stops of the joints it can sweep with the view kept);
- ours_delta: the same, then delta refinement at the grasp pose before the jaw closes.

Success: the puck LIFTED_M or more above where it stood after the lift and HOLD_S more seconds.
Grasp-point error: at the grasp pose, just before the jaw closes, the distance from the fingers'
holding point (true link angles, forward kinematics) to the puck's levelled grasp frame where it stood.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.model.grasp_plan import (GraspPlan, UnreachableGraspError, levelled, on_the_table, plan_grasp,
                                          upright)
from fidex_graph.model.objects import load_objects
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import transform_points
from fidex_graph.solve.pipeline import FramePipeline
from fidex.service.control import observed_joints
from fidex.service.excitation import SweepShape
from fidex.service.grasp import HOLD_S, LIFTED_M, Calibration, Refinement, carry_out, planning_bounds
from fidex.service.sim.ramped_arm import RampedArm
from fidex.service.sim.world import sample_world
from fidex.tools.bench.control import (CORRECTIONS, TOLERANCE_RAD, frame_estimator, go, middle_pose_offsets,
                                       sweep_calibration)

GRASP_METHODS = ("naive", "middle_pose", "single_image", "ours", "ours_delta")
OBJECT = "puck"  # the paper's


@dataclass(frozen=True)
class GraspTable:
    rows: list[dict]  # one per method of GRASP_METHODS
    unreachable: int  # worlds drawn and passed over: the puck out of the plan's reach at its true pose
    unseen: int  # worlds passed over: the start image did not locate the puck
    # every grasp: placement (from 1), method, rise_m (None: not planned as seen), jaw_short_rad (GraspOutcome's),
    # grasp_error_mm, jaw_offset_error_rad (the calibration's jaw offset minus the true one)
    trials: list[dict]

    def as_json(self) -> dict:
        """The table as results.json's `grasp` (docs/benchmark.md)."""
        return {"rows": self.rows, "unreachable": self.unreachable, "unseen": self.unseen, "trials": self.trials}


def grasp_bench(robot: Robot, seed: int, placements: int, progress, sweep: SweepShape = SweepShape()) -> GraspTable:
    """Rows per method of GRASP_METHODS: `grasps` tried, `success` their share lifted and held,
    `grasp_error_mm` the median grasp-point error (None when no grasp got to closing). Worlds are
    drawn until N have the puck within the plan's reach at its true pose and located by the start
    image (the paper's grasps start from a puck in view); one whose seen pose is out of reach fails
    every method."""
    puck, = load_objects(OBJECT, robot)
    fingers = robot.facts.fingers
    lifted = {method: [] for method in GRASP_METHODS}
    errors_mm = {method: [] for method in GRASP_METHODS}
    drawn = unreachable = unseen = 0
    trials = []
    while len(lifted["naive"]) < placements:
        rng = np.random.default_rng([seed, 9, drawn])
        drawn += 1
        with sample_world(robot, rng, objects=(puck,)) as world:
            arm = RampedArm(world)
            start = arm.reading()
            stood = world.base_T_objects()[OBJECT]
            true_start = world.link_angles()
            if _plan(robot, puck, stood, true_start, rng) is None:
                unreachable += 1
                continue
            estimate = frame_estimator(FramePipeline(robot, world.camera, EstimatorConfig.for_robot(robot),
                                                     objects=(puck,)), arm)
            base_p_grasp = levelled(stood @ puck.grasp.object_T_grasp)[:3, 3]
            single = estimate(world.render())
            if OBJECT not in (single.objects or {}) or single.base_T_camera is None:
                unseen += 1
                continue
            plan = _seen_plan(robot, puck, single, start, rng)
            placement = len(lifted["naive"]) + 1
            if plan is None:
                for method in GRASP_METHODS:
                    lifted[method].append(False)
                    trials.append({"placement": placement, "method": method, "rise_m": None})
                progress("grasp", len(lifted["naive"]), placements)
                continue
            single_offsets = {name: single.offsets[name] for name in observed_joints(single)} if single.offsets else {}
            swept = sweep_calibration(robot, arm, single.base_T_camera, sweep)
            names = robot.model.joint_names
            ours = Calibration(dict(zip(names, swept.offsets.tolist())), dict(zip(names, swept.play.tolist())))
            calibrations = {"naive": Calibration({}, None),
                            "middle_pose": Calibration(middle_pose_offsets(world, np.random.default_rng([seed, 9, drawn, 1])),
                                                       None),
                            "single_image": Calibration(single_offsets, None), "ours": ours, "ours_delta": ours}
            for method in GRASP_METHODS:
                go(arm, start)
                world.place_object(OBJECT, stood)
                world.settle()
                refinement = Refinement(world.render, estimate, TOLERANCE_RAD, CORRECTIONS) \
                    if method == "ours_delta" else None

                def at_grasp() -> None:
                    base_T_link = world.base_T_links()[fingers.link]
                    held = transform_points(base_T_link, fingers.link_p_grasp(plan.width_m)[None])[0]
                    errors_mm[method].append(float(np.linalg.norm(held - base_p_grasp) * 1000))

                outcome = carry_out(arm, plan, names, robot.facts.gripper_joint, lambda: calibrations[method],
                                    refinement, before_closing=at_grasp)
                world.step(HOLD_S)
                rise = float(world.base_T_objects()[OBJECT][2, 3] - stood[2, 3])
                lifted[method].append(rise >= LIFTED_M)
                jaw = robot.facts.gripper_joint
                trials.append({"placement": placement, "method": method, "rise_m": rise,
                               "jaw_short_rad": outcome.jaw_short_rad, "grasp_error_mm": errors_mm[method][-1],
                               "jaw_offset_error_rad": calibrations[method].offsets.get(jaw, 0.0)
                               - world.true_offsets[jaw]})
            progress("grasp", len(lifted["naive"]), placements)
    return GraspTable([{"method": method, "grasps": len(lifted[method]), "success": float(np.mean(lifted[method])),
             "lifted": int(np.sum(lifted[method])),
             "grasp_error_mm": float(np.median(errors_mm[method])) if errors_mm[method] else None}
            for method in GRASP_METHODS], unreachable, unseen, trials)


def _seen_plan(robot: Robot, puck, single, start: dict[str, float], rng: np.random.Generator) -> GraspPlan | None:
    """The plan from the start image's view of the puck, stood upright and slid onto the table as `fidex grasp` does,
    the IK from the readings plus the image's offsets (None: out of reach as seen)."""
    seen = single.objects[OBJECT]
    stood = upright(puck, seen.base_T_object, seen.boards)
    base_T_object = on_the_table(puck, stood, single.base_T_camera[:3, 3], robot.facts.mounting_plane_z, seen.sigmas[1])
    offsets = single.offsets or {}
    return _plan(robot, puck, base_T_object, np.array([start[name] + offsets.get(name, 0.0)
                                                       for name in robot.model.joint_names]), rng)


def _plan(robot: Robot, puck, base_T_object: np.ndarray, angles: np.ndarray, rng: np.random.Generator
          ) -> GraspPlan | None:
    try:
        return plan_grasp(robot, puck, base_T_object, angles, *planning_bounds(robot), rng)
    except UnreachableGraspError:
        return None

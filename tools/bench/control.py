"""The control table of `fidex bench`: reaching target poses through miscalibrated servos.

Each world (its own offsets and gear play) is calibrated three ways at its start pose; then for
each target, drawn with its camera like fidex_graph.synthetic.scenes's scenes so the boards are
seen, the arm leaves from that same start pose for every method and moves as `fidex move` moves
it (fidex.service.sim.ramped_arm):

- naive_move: the target sent as it is, through the encoders' miscalibration;
- middle_pose: LeRobot's manual calibration, simulated (`middle_pose_offsets`), the target minus
  its offsets sent as LeRobot sends it;
- single_image: the offsets from one image at the start pose (the paper's calibration), through
  fidex's command policy (fidex.service.control.hold: approached from below, the readings held
  at their goal);
- ours_no_delta: the calibration sweep's offsets and play (fidex.service.sweep, over the joints
  whose boards stay in view as they sweep; the solve still estimates every joint), the same policy,
  the play on the side the link will rest on, as the sweep counted sides: gravity's or the
  approach's (fidex.service.control.calibrated_goal);
- ours_delta: the same, then up to CORRECTIONS delta-refinement steps (fidex.service.control.move).

Scores compare the true final pose with the target: end-effector error, the IoU of the
robot's masks at the two poses, from the target's camera, and the largest joint error.
"""

from __future__ import annotations

import numpy as np

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.reading_model import ReadingModel
from fidex_graph.solve.estimator import FrameEstimate
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import sample_scene
from fidex.service.control import calibrated_goal, hold, move, observed_joints, reading_goal
from fidex.service.excitation import SweepShape
from fidex.service.sim.ramped_arm import RampedArm
from fidex.service.sim.world import SimWorld
from fidex.service.sweep import plan_sweep, run_sweep, solve_sweep
from fidex.tools.bench.metrics import FrameScore, score

CONTROL_METHODS = ("naive_move", "middle_pose", "single_image", "ours_no_delta", "ours_delta")
CORRECTIONS = 3
TOLERANCE_RAD = np.radians(0.1)
# LeRobot's manual calibration: the person holds the arm at the middle of its range by eye. Assumed
# (not measured): each link lands within a normal error of this sigma of the middle pose, a person
# lining links up by eye to a few degrees (3 deg is 5 mm at the end of a 10 cm link).
MIDDLE_POSE_SIGMA_DEG = 3.0


def middle_pose_offsets(world: SimWorld, rng: np.random.Generator) -> dict[str, float]:
    """The offsets (rad) LeRobot's manual calibration leaves on `world`'s arm: a person holds it, torque
    off, at the middle pose up to a normal MIDDLE_POSE_SIGMA_DEG error e per joint, its links
    anywhere within the play u of their motors; the calibration takes the reading there for the
    middle pose, so offset = true offset - e + u."""
    faults = world.faults
    eye = rng.normal(0.0, np.radians(MIDDLE_POSE_SIGMA_DEG), len(faults.offsets_rad))
    play = rng.uniform(-faults.backlash_rad, faults.backlash_rad)
    return dict(zip(world.robot.model.joint_names, (faults.offsets_rad - eye + play).tolist()))


def sweep_calibration(robot: Robot, arm: RampedArm, base_T_camera: np.ndarray, shape: SweepShape) -> ReadingModel:
    """The calibration sweep on the simulated arm, as `fidex calibrate --sweep` runs it, the view kept
    from `base_T_camera` (the start image's estimate), over the joints it can sweep from there (none:
    the start's frames alone); the arm is left where the sweep ends."""
    stops = plan_sweep(robot, arm.world.camera, base_T_camera, arm.reading(), shape, sweepable_only=True)
    frames = run_sweep(arm, arm.look, stops, robot.model.joint_names, shape.frames_per_stop)
    return solve_sweep(robot, arm.world.camera, frames)[-1]


def control(robot: Robot, seed: int, worlds: int, targets_per_world: int, progress,
            sweep: SweepShape = SweepShape()) -> list[dict]:
    """One row per method of CONTROL_METHODS: medians over every target of mask_iou, ee_trans_mm,
    ee_rot_deg, arm_joint_max_deg (the largest |error| of the joints but the jaw, deg) and jaw_deg
    (|the jaw's error|, deg; None without one), `frames` the number of targets, `corrections` the
    mean delta steps taken."""
    names = robot.model.joint_names
    jaw = names.index(robot.facts.gripper_joint) if robot.facts.gripper_joint in names else None
    arm_joints = [i for i in range(len(names)) if i != jaw]
    scores = {name: [] for name in CONTROL_METHODS}
    corrections = []
    for w in range(worlds):
        rng = np.random.default_rng([seed, 4, w])
        first = sample_scene(robot, rng)
        with SimWorld(robot, rng, first.camera, first.base_T_camera, initial_angles=first.angles) as world:
            world.settle()
            arm = RampedArm(world)
            pipeline = FramePipeline(robot, world.camera, EstimatorConfig.for_robot(robot))
            start = arm.reading()  # commanding the readings holds the arm where it is
            single = frame_estimator(pipeline, arm)(world.render())
            single_offsets = {name: single.offsets[name] for name in observed_joints(single)} if single.offsets else {}
            middle = middle_pose_offsets(world, np.random.default_rng([seed, 4, w, 1]))
            swept = sweep_calibration(robot, arm, single.base_T_camera if single.base_T_camera is not None
                                      else world.base_T_camera, sweep)
            offsets, play = dict(zip(names, swept.offsets.tolist())), dict(zip(names, swept.play.tolist()))
            gravity_sided = [] if swept.gravity_sided is None else \
                [name for name, held in zip(names, swept.gravity_sided) if held]
            for t in range(targets_per_world):
                scene = sample_scene(robot, rng)
                world.set_camera(scene.base_T_camera)
                target = dict(zip(names, scene.angles.tolist()))
                finals = {}
                for method, goal in (("naive_move", target), ("middle_pose", reading_goal(target, middle))):
                    go(arm, start)
                    go(arm, goal)
                    finals[method] = world.link_angles()
                go(arm, start)
                hold(arm, reading_goal(target, single_offsets))
                finals["single_image"] = world.link_angles()
                go(arm, start)
                at_rest = []  # the true link angles at each step's capture

                def capture() -> np.ndarray:
                    at_rest.append(world.link_angles())
                    return world.render()

                result = move(arm, capture, frame_estimator(pipeline, arm), target,
                              calibrated_goal(robot.model, target, offsets, play, gravity_sided),
                              tolerance_rad=TOLERANCE_RAD, max_corrections=CORRECTIONS)
                finals["ours_no_delta"], finals["ours_delta"] = at_rest[0], at_rest[-1]
                corrections.append(len(result.steps) - 1)
                target_mask = world.render_robot_mask_at(scene.angles, scene.base_T_camera)
                for name, final in finals.items():
                    scores[name].append(_score(robot, world, scene, target_mask, final))
                progress("control", w * (targets_per_world + 1) + t + 2, worlds * (targets_per_world + 1))
    return [{"method": name, **{key: float(np.median([getattr(s, key) for s in scores[name]]))
                                for key in ("mask_iou", "ee_trans_mm", "ee_rot_deg")},
             "arm_joint_max_deg": float(np.median([np.degrees(np.max(np.abs(s.joint_errors_rad[arm_joints])))
                                                   for s in scores[name]])),
             "jaw_deg": None if jaw is None else float(np.median([np.degrees(abs(s.joint_errors_rad[jaw]))
                                                                  for s in scores[name]])),
             "frames": len(scores[name]), "corrections": float(np.mean(corrections)) if name == "ours_delta" else 0.0}
            for name in CONTROL_METHODS]


def frame_estimator(pipeline: FramePipeline, arm: RampedArm):
    def estimate(image: np.ndarray) -> FrameEstimate:
        return pipeline.process(image, arm.reading()).estimate
    return estimate


def go(arm: RampedArm, command: dict[str, float]) -> None:
    arm.command(command)
    arm.settle()


def _score(robot: Robot, world: SimWorld, scene, target_mask: np.ndarray, final: np.ndarray) -> FrameScore:
    mask = world.render_robot_mask_at(final, scene.base_T_camera)
    return score(robot, scene.angles, scene.base_T_camera, target_mask, final, scene.base_T_camera, mask, 0.0)

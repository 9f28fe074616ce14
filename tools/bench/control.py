"""The control table of `fidex bench`: reaching target poses through miscalibrated servos.

Each world (its own offsets and backlash) is calibrated from one image at its start pose; then
for each target, drawn with its camera like fidex_graph.synthetic.scenes's scenes so the boards are
seen, the arm starts from that same start pose for every method:

- naive_move: the target angles sent as they are;
- ours_no_delta: target - the calibrated offsets (fidex.service.control.calibrated_command);
- ours_delta: the same, then up to CORRECTIONS delta-refinement steps (fidex.service.control.move).

Scores compare the true final pose with the target: end-effector error and the IoU of the
robot's masks at the two poses, from the target's camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.solve.estimator import FrameEstimate
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.model.robots import Robot
from fidex_graph.synthetic.scenes import sample_scene
from fidex.service.control import move, observed_joints
from fidex.service.sim.world import SimWorld
from fidex.tools.bench.metrics import FrameScore, score

CONTROL_METHODS = ("naive_move", "ours_no_delta", "ours_delta")
CORRECTIONS = 3
TOLERANCE_RAD = np.radians(0.1)


@dataclass
class _Recorder:
    """A SimWorld as fidex.service.control's plant; `capture` (once per step, at rest) also keeps the true
    link angles (rad)."""

    world: SimWorld
    finals: list[np.ndarray] = field(default_factory=list)

    def command(self, targets: dict[str, float]) -> dict[str, float]:
        return self.world.command(targets)

    def settle(self) -> None:
        self.world.settle()

    def capture(self) -> np.ndarray:
        self.finals.append(self.world.link_angles())
        return self.world.render()


def control(robot: Robot, seed: int, worlds: int, targets_per_world: int, progress) -> list[dict]:
    """One row per method of CONTROL_METHODS: medians of mask_iou, ee_trans_mm, ee_rot_deg over
    every target, `frames` the number of targets, `corrections` the mean delta steps taken."""
    scores = {name: [] for name in CONTROL_METHODS}
    corrections = []
    for w in range(worlds):
        rng = np.random.default_rng([seed, 4, w])
        first = sample_scene(robot, rng)
        with SimWorld(robot, rng, first.camera, first.base_T_camera, initial_angles=first.angles) as world:
            world.settle()
            pipeline = FramePipeline(robot, world.camera, EstimatorConfig.for_robot(robot))
            calibration = _estimate(pipeline, world)(world.render())
            seen = observed_joints(calibration)
            offsets = {name: calibration.offsets[name] for name in seen} if calibration.offsets else {}
            start = world.encoder_readings()  # commanding the readings holds the arm where it is
            for t in range(targets_per_world):
                scene = sample_scene(robot, rng)
                world.set_camera(scene.base_T_camera)
                target = dict(zip(robot.model.joint_names, scene.angles.tolist()))
                _back_to(world, start)
                world.command(target)
                world.settle()
                finals = {"naive_move": world.link_angles()}
                _back_to(world, start)
                recorder = _Recorder(world)
                result = move(recorder, recorder.capture, _estimate(pipeline, world), target, offsets,
                              tolerance_rad=TOLERANCE_RAD, max_corrections=CORRECTIONS)
                finals["ours_no_delta"], finals["ours_delta"] = recorder.finals[0], recorder.finals[-1]
                corrections.append(len(result.steps) - 1)
                target_mask = world.render_robot_mask_at(scene.angles, scene.base_T_camera)
                for name, final in finals.items():
                    scores[name].append(_score(robot, world, scene, target_mask, final))
                progress("control", w * targets_per_world + t + 1, worlds * targets_per_world)
    return [{"method": name, **{key: float(np.median([getattr(s, key) for s in scores[name]]))
                                for key in ("mask_iou", "ee_trans_mm", "ee_rot_deg")},
             "frames": len(scores[name]), "corrections": float(np.mean(corrections)) if name == "ours_delta" else 0.0}
            for name in CONTROL_METHODS]


def _estimate(pipeline: FramePipeline, world: SimWorld):
    def estimate(image: np.ndarray) -> FrameEstimate:
        return pipeline.process(image, world.encoder_readings()).estimate
    return estimate


def _back_to(world: SimWorld, start: dict[str, float]) -> None:
    """Every method leaves from the same pose (`start`, command frame), so the play starts alike."""
    world.command(start)
    world.settle()


def _score(robot: Robot, world: SimWorld, scene, target_mask: np.ndarray, final: np.ndarray) -> FrameScore:
    mask = world.render_robot_mask_at(final, scene.base_T_camera)
    return score(robot, scene.angles, scene.base_T_camera, target_mask, final, scene.base_T_camera, mask, 0.0)


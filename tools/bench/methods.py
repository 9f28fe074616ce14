"""The methods compared in `fidex bench`, each a function of one simulated frame.

- ours_enc / ours_noenc: the per-frame GTSAM estimator with and without encoder readings;
- just_enc: forward kinematics of the raw readings, camera from the base board's PnP alone;
- fidex_baseline: the released reference method rebuilt (tools/bench/baseline.py), from zeros.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from fidex_graph.vision.board_observation import board_pose_hypotheses, refined_pose
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.solve.estimator import FAILED, estimate_frame
from fidex_graph.model.robots import Robot
from fidex_graph.model.transforms import invert
from fidex.tools.bench.baseline import ReferenceMethod
from fidex.tools.bench.frames import SimFrame


@dataclass(frozen=True)
class MethodResult:
    angles: np.ndarray | None  # (n,) rad; None when the method gave no answer
    base_T_camera: np.ndarray | None
    ms: float  # the method's own time on this frame, detections given


class Methods:
    """Holds what the methods reuse across frames."""

    names = ("ours_enc", "ours_noenc", "just_enc", "fidex_baseline")

    def __init__(self, robot: Robot):
        self.robot = robot
        self.config = EstimatorConfig.for_robot(robot)
        self.reference = ReferenceMethod(robot.model)

    def run(self, name: str, frame: SimFrame) -> MethodResult:
        return getattr(self, name)(frame)

    def ours_enc(self, frame: SimFrame) -> MethodResult:
        return self._ours(frame, frame.encoders)

    def ours_noenc(self, frame: SimFrame) -> MethodResult:
        return self._ours(frame, None)

    def _ours(self, frame: SimFrame, encoders) -> MethodResult:
        camera = frame.world.camera
        estimate = estimate_frame(self.robot.model, frame.observations, camera, (camera.width, camera.height),
                                  encoders, self.config)
        if estimate.status == FAILED:
            return MethodResult(None, None, estimate.estimate_ms)
        angles = np.array([estimate.joints[n] for n in self.robot.model.joint_names])
        return MethodResult(angles, estimate.base_T_camera, estimate.estimate_ms)

    def just_enc(self, frame: SimFrame) -> MethodResult:
        start = time.perf_counter()
        angles = np.array([frame.encoders[n] for n in self.robot.model.joint_names])
        base = [o for o in frame.observations if o.board.link == self.robot.model.root]
        if not base:
            return MethodResult(None, None, _ms(start))
        camera_matrix = frame.world.camera.camera_matrix
        camera_T_board, _ = refined_pose(base[0], board_pose_hypotheses(base[0], camera_matrix)[0].camera_T_board,
                                         camera_matrix, self.config.marker_corner_sigma_px)
        base_T_camera = invert(camera_T_board @ invert(base[0].board.link_T_board))
        return MethodResult(angles, base_T_camera, _ms(start))

    def fidex_baseline(self, frame: SimFrame) -> MethodResult:
        result = self.reference.estimate(frame.observations, frame.world.camera.camera_matrix)
        return MethodResult(result.angles if result.ok else None, result.base_T_camera, result.total_ms)


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3

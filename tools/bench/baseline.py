"""The reference method, rebuilt from its published description, for side-by-side benchmarks.

What the released Fiducial Exoskeletons code does (FACTS.md), redone here on our spec and
detections: per-board PnP keeping the lower-error IPPE solution, the camera from the base
board alone, then differential IK with mink — one FrameTask per detected link (position cost
1.0, orientation cost 0.03), `solve_ik(dt=0.005, solver="daqp")` within the joint limits,
integrated for 15-55 iterations from zeros (or the encoders). No uncertainties and no answer
without the base board. It is given every board of our spec, the jaw's included, which the
original layout lacked.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from fidex_graph.vision.board_observation import BoardObservation, board_pose_hypotheses
from fidex_graph.model.robot_model import RobotModel
from fidex_graph.model.transforms import invert

POSITION_COST = 1.0
ORIENTATION_COST = 0.03
DT = 0.005
MIN_ITERATIONS, MAX_ITERATIONS = 15, 55
STEP_TOLERANCE_RAD = 1e-6
# Joints no task constrains (a hidden wrist, the jaw) make the QP singular at mink's default
# damping (1e-12) and its steps explode; a competent rebuild damps them.
DAMPING = 1e-3


@dataclass(frozen=True)
class BaselineEstimate:
    ok: bool
    reason: str
    angles: np.ndarray | None  # (n,) rad, model order
    base_T_camera: np.ndarray | None  # 4x4 (m)
    iterations: int
    solve_ms: float  # IK alone, like the paper's "optimisation" time
    total_ms: float  # PnP + IK


def kinematic_mjcf(model: RobotModel) -> str:
    """A MuJoCo model of the bare kinematic chain: one body per link, one hinge per joint."""
    children: dict[str, list[int]] = {}
    for j, joint in enumerate(model.joints):
        children.setdefault(joint.parent, []).append(j)

    def body(j: int) -> str:
        joint = model.joints[j]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, joint.parent_T_child_zero[:3, :3].ravel())
        inner = "".join(body(k) for k in children.get(joint.child, []))
        return (f'<body name="{joint.child}" pos="{_numbers(joint.parent_T_child_zero[:3, 3])}" quat="{_numbers(quat)}">'
                f'<inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/>'
                f'<joint name="{joint.name}" type="hinge" axis="{_numbers(joint.axis)}" '
                f'range="{joint.lower} {joint.upper}" limited="true"/>{inner}</body>')

    roots = "".join(body(j) for j in children.get(model.root, []))
    return (f'<mujoco model="{model.name}"><compiler angle="radian"/>'
            f'<worldbody><body name="{model.root}">{roots}</body></worldbody></mujoco>')


def _numbers(values) -> str:
    return " ".join(repr(float(v)) for v in values)


class ReferenceMethod:
    def __init__(self, model: RobotModel):
        self.model = model
        self._mujoco = mujoco.MjModel.from_xml_string(kinematic_mjcf(model))
        self._configuration = mink.Configuration(self._mujoco)
        self._limits = [mink.ConfigurationLimit(self._mujoco)]

    def estimate(self, observations: list[BoardObservation], camera_matrix: np.ndarray,
                 start_angles: np.ndarray | None = None) -> BaselineEstimate:
        start = time.perf_counter()
        camera_T_link = {}
        for observation in observations:
            best = board_pose_hypotheses(observation, camera_matrix)[0]  # the lower-error IPPE solution
            camera_T_link[observation.board.link] = best.camera_T_board @ invert(observation.board.link_T_board)
        if self.model.root not in camera_T_link:
            return BaselineEstimate(False, "no base board", None, None, 0, 0.0, _ms(start))
        base_T_camera = invert(camera_T_link[self.model.root])
        tasks = []
        for link, pose in camera_T_link.items():
            if link == self.model.root:
                continue
            task = mink.FrameTask(link, "body", position_cost=POSITION_COST, orientation_cost=ORIENTATION_COST)
            task.set_target(mink.SE3.from_matrix(base_T_camera @ pose))
            tasks.append(task)
        angles = np.zeros(len(self.model.joints)) if start_angles is None else np.asarray(start_angles, float)
        self._configuration.update(np.clip(angles, self.model.lower, self.model.upper))
        ik_start = time.perf_counter()
        iterations = 0
        while tasks and iterations < MAX_ITERATIONS:
            velocity = mink.solve_ik(self._configuration, tasks, DT, solver="daqp", damping=DAMPING,
                                     limits=self._limits)
            self._configuration.integrate_inplace(velocity, DT)
            iterations += 1
            if iterations >= MIN_ITERATIONS and np.linalg.norm(velocity) * DT < STEP_TOLERANCE_RAD:
                break
        solve_ms = _ms(ik_start)
        return BaselineEstimate(True, "", self._configuration.q.copy(), base_T_camera, iterations, solve_ms,
                                _ms(start))


def _ms(start: float) -> float:
    return (time.perf_counter() - start) * 1e3

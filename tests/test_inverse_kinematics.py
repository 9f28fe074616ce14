"""Numerical IK against forward kinematics: targets made by FK from known angles are reached again,
targets out of reach say so, limits hold, and a top-down grasp of a shipped object is found."""

import numpy as np
import pytest

from fidex_graph.model.grasping import grasp_target, solve_grasp
from fidex_graph.model.inverse_kinematics import InverseKinematicsError, IkTarget, solve_ik, target_errors
from fidex_graph.model.objects import load_object
from fidex_graph.model.transforms import make_transform

APPROACH = np.array([0.0, -1.0, 0.0])  # the SO-100 fingers' approach in the gripper frame
CLOSING = np.array([-1.0, 0.0, 0.0])


def fk_target(model, angles, point, *axes):
    """The target that `angles` reach: the point and each axis where FK puts them."""
    base_T_link = model.link_poses(angles)["gripper"]
    base_R_link = base_T_link[:3, :3]
    return IkTarget("gripper", point, base_R_link @ point + base_T_link[:3, 3],
                    tuple((axis, base_R_link @ axis) for axis in axes))


@pytest.mark.parametrize("axes", [(APPROACH,), (APPROACH, CLOSING)], ids=["point and approach", "full orientation"])
def test_targets_made_by_forward_kinematics_are_reached_again(so100, axes):
    model, facts = so100.model, so100.facts
    rng = np.random.default_rng(11)
    point = facts.fingers.link_p_grasp(0.04)
    for _ in range(25):
        truth = rng.uniform(facts.working_lower_rad, facts.working_upper_rad)
        start = np.zeros(6)
        start[5] = 0.7  # the jaw does not move the gripper link: it keeps its start
        result = solve_ik(model, fk_target(model, truth, point, *axes), start, rng=rng)
        assert result.converged
        assert result.position_error_m < 1e-6 and result.direction_error_rad < 1e-6
        assert np.all(result.angles >= model.lower) and np.all(result.angles <= model.upper)
        assert result.angles[5] == 0.7
        # the reported errors are the errors at the angles returned
        position, direction = target_errors(model, fk_target(model, truth, point, *axes), result.angles)
        assert position == pytest.approx(result.position_error_m, abs=1e-12)
        assert direction == pytest.approx(result.direction_error_rad, abs=1e-9)


def test_targets_out_of_reach_report_failure(so100):
    model = so100.model
    rng = np.random.default_rng(12)
    point = so100.facts.fingers.link_p_grasp(0.04)
    far = IkTarget("gripper", point, (0.0, -0.7, 0.1))  # the arm is ~0.45 m long
    low = IkTarget("gripper", point, (0.0, -0.45, 0.0125), ((APPROACH, (0.0, 0.0, -1.0)),))  # beyond top-down reach
    for target in (far, low):
        result = solve_ik(model, target, np.zeros(6), rng=rng, restarts=4)
        assert not result.converged  # and not by a hair: centimetres or tenths of a radian off
        assert result.position_error_m > 0.01 or result.direction_error_rad > 0.1


def test_the_limits_given_are_kept_and_can_make_a_target_unreachable(so100):
    model = so100.model
    rng = np.random.default_rng(13)
    truth = np.array([0.6, -1.5, 1.8, 0.9, 0.3, 0.0])
    target = fk_target(model, truth, np.zeros(3), APPROACH)
    lower, upper = model.lower.copy(), model.upper.copy()
    upper[0] = 0.3  # shoulder_pan may not reach 0.6 rad, which this target needs (nothing else turns the arm)
    result = solve_ik(model, target, np.zeros(6), rng=rng, restarts=4, lower=lower, upper=upper)
    assert not result.converged
    assert np.all(result.angles <= upper + 1e-12) and np.all(result.angles >= lower - 1e-12)
    assert result.angles[0] == pytest.approx(0.3)


def test_a_top_down_grasp_points_the_fingers_down_and_closes_them_along_the_grasp_x(so100):
    puck = load_object("puck")
    yaw = 0.8
    base_T_grasp = make_transform(np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]),
                                  (0.05, -0.22, 0.0125))
    result = solve_grasp(so100, base_T_grasp, puck.grasp.width, np.zeros(6), rng=np.random.default_rng(14),
                         standoff_m=0.05)
    assert result.converged
    base_T_gripper = so100.model.link_poses(result.angles)["gripper"]
    fingers = so100.facts.fingers
    np.testing.assert_allclose(base_T_gripper[:3, :3] @ fingers.approach, (0, 0, -1), atol=1e-5)
    closing = base_T_gripper[:3, :3] @ fingers.closing
    assert abs(closing @ base_T_grasp[:3, 0]) == pytest.approx(1.0, abs=1e-9)
    held = base_T_gripper[:3, :3] @ fingers.link_p_grasp(puck.grasp.width) + base_T_gripper[:3, 3]
    np.testing.assert_allclose(held, base_T_grasp[:3, 3] + (0, 0, 0.05), atol=1e-6)  # 5 cm above, standing off
    assert grasp_target(fingers, base_T_grasp, 0.056, flipped=True).alignments[1][1] @ base_T_grasp[:3, 0] == -1.0


def test_bad_targets_are_refused(so100):
    with pytest.raises(InverseKinematicsError, match="no link"):
        solve_ik(so100.model, IkTarget("hand", np.zeros(3), np.zeros(3)), np.zeros(6))
    with pytest.raises(InverseKinematicsError, match="unit vector"):
        IkTarget("gripper", np.zeros(3), np.zeros(3), ((np.array([0.0, 2.0, 0.0]), np.array([0.0, 0.0, 1.0])),))

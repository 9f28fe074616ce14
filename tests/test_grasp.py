"""`fidex grasp`: the plan against forward kinematics and the envelope, its one-line refusals, and the
whole grasp end to end on the simulated arm (world, actuator and estimator as real processes), the
puck's rise read from the world's truth."""

import json
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh

from fidex_graph.model.grasp_plan import (FINGER_CLEARANCE_M, LIFT_M, OPEN_RAD, PRE_GRASP_M, SQUEEZE_RAD,
                                          UnreachableGraspError, on_the_table, plan_grasp, upright)
from fidex_graph.model.objects import load_objects
from fidex_graph.model.transforms import axis_angle_to_matrix, transform_points
from fidex.service import protocol
from fidex.service.grasp import motion_sides, planning_bounds
from fidex.service.protocol import ObjectMessage, SimTruthMessage
from fidex_graph.model.objects import standing_pose
from fidex.tools.cli import main
from fidex.tools.demo.processes import Children
from zenoh_helpers import REPO, config, free_endpoint

TABLE_Z = 0.0


@pytest.fixture(scope="module")
def puck(so100):
    return load_objects("puck", so100)[0]


def plan_at(so100, puck, xy, yaw=0.3):
    return plan_grasp(so100, puck, standing_pose(puck, np.array(xy), yaw, TABLE_Z), np.zeros(6),
                      *planning_bounds(so100), np.random.default_rng(1))


def grasp_point(so100, angles, width):
    """Where the fingers hold an object `width` across at `angles` (base frame, m)."""
    fingers = so100.facts.fingers
    base_T_link = so100.model.link_poses(angles)[fingers.link]
    return transform_points(base_T_link, fingers.link_p_grasp(width)[None])[0]


def test_the_plan_puts_the_grasp_point_on_the_grasp_frame_and_above_it(so100, puck):
    plan = plan_at(so100, puck, (0.05, -0.2))
    assert plan.width_m == pytest.approx(puck.grasp.width + 2 * FINGER_CLEARANCE_M)
    origin, approach = plan.base_T_grasp[:3, 3], -plan.base_T_grasp[:3, 2]
    np.testing.assert_allclose(approach, [0, 0, -1], atol=1e-9)  # standing upright: a top-down grasp
    for angles, back in ((plan.pre_grasp, PRE_GRASP_M), (plan.grasp, 0.0), (plan.lift, LIFT_M)):
        error = np.linalg.norm(grasp_point(so100, angles, plan.width_m) - (origin - back * approach))
        assert error < 1e-3, error
    jaw = so100.model.joint_index(so100.facts.gripper_joint)
    assert plan.pre_grasp[jaw] == plan.grasp[jaw] == OPEN_RAD and plan.lift[jaw] == SQUEEZE_RAD
    lower, upper = planning_bounds(so100)
    assert np.all(lower > so100.model.lower) and np.all(upper < so100.model.upper)  # inside the envelope
    for angles in plan.poses().values():
        assert np.all(angles >= lower) and np.all(angles <= upper)
    # one IK branch: the descent and the lift are short moves of the arm
    assert np.abs(plan.grasp - plan.pre_grasp).max() < 0.5 and np.abs(plan.lift - plan.grasp)[:jaw].max() < 0.5


@pytest.mark.parametrize("axis, angle", [((1.0, 0.0, 0.0), 4.0), ((0.0, 1.0, 0.0), -7.0), ((0.0, 1.0, 0.0), 80.0)])
def test_a_tilted_estimate_is_grasped_straight_down_at_the_same_yaw(so100, puck, axis, angle):
    upright = standing_pose(puck, np.array([0.05, -0.2]), 0.3, TABLE_Z)
    tilted = upright.copy()
    tilted[:3, :3] = upright[:3, :3] @ axis_angle_to_matrix(np.array(axis), np.radians(angle))
    plan = plan_grasp(so100, puck, tilted, np.zeros(6), *planning_bounds(so100), np.random.default_rng(1))
    np.testing.assert_allclose(plan.base_T_grasp, upright @ puck.grasp.object_T_grasp, atol=1e-12)


def test_a_pose_seen_too_near_slides_along_the_sight_onto_the_table(puck):
    standing = standing_pose(puck, np.array([0.05, -0.2]), 0.3, TABLE_Z)
    base_p_camera = np.array([0.1, -0.7, 0.4])
    seen = standing.copy()
    seen[:3, 3] += 0.02 * (base_p_camera - standing[:3, 3]) / np.linalg.norm(base_p_camera - standing[:3, 3])
    np.testing.assert_allclose(on_the_table(puck, seen, base_p_camera, TABLE_Z), standing, atol=1e-12)
    on_a_box = standing.copy()
    on_a_box[2, 3] += 0.1  # standing 10 cm up, on something: not slid down to the table
    np.testing.assert_array_equal(on_the_table(puck, on_a_box, base_p_camera, TABLE_Z), on_a_box)


def test_a_pose_seen_further_off_slides_only_as_far_as_its_sigma_along_the_sight_allows(puck):
    standing = standing_pose(puck, np.array([0.05, -0.2]), 0.3, TABLE_Z)
    base_p_camera = np.array([0.1, -0.7, 0.4])
    sight = (base_p_camera - standing[:3, 3]) / np.linalg.norm(base_p_camera - standing[:3, 3])
    seen = standing.copy()
    seen[:3, 3] += 0.05 * sight  # 50 mm too near: beyond MAX_SLIDE_M
    loose = np.full(3, 0.02)  # 20 mm every way: 3 sigma along the sight is 60 mm
    np.testing.assert_allclose(on_the_table(puck, seen, base_p_camera, TABLE_Z, loose), standing, atol=1e-12)
    tight = np.full(3, 0.005)  # 5 mm every way: 50 mm is 10 sigma, the estimate stands
    np.testing.assert_array_equal(on_the_table(puck, seen, base_p_camera, TABLE_Z, tight), seen)


def test_a_pose_on_the_wrong_tilt_branch_stands_upright_about_its_board(puck):
    standing = standing_pose(puck, np.array([0.05, -0.2]), 0.3, TABLE_Z)
    board = standing @ puck.boards[0].link_T_board
    tipped = np.eye(4)  # 73 degrees over about the object's x through the board's centre (x keeps the yaw)
    tipped[:3, :3] = axis_angle_to_matrix(standing[:3, 0], np.radians(73.0))
    tipped[:3, 3] = board[:3, 3] - tipped[:3, :3] @ board[:3, 3]
    seen = tipped @ standing
    assert np.linalg.norm(seen[:3, 3] - standing[:3, 3]) > 0.01  # the centre swung off with the tilt
    np.testing.assert_allclose(upright(puck, seen, ["top"]), standing, atol=1e-12)
    np.testing.assert_allclose(upright(puck, seen), standing, atol=1e-12)  # no board named: all its boards


def test_an_object_out_of_reach_is_refused_in_one_line(so100, puck):
    with pytest.raises(UnreachableGraspError) as raised:
        plan_at(so100, puck, (0.0, -0.6))
    message = str(raised.value)
    assert "\n" not in message and message.startswith("object puck at (") and "out of reach" in message


def test_narrow_bounds_keep_the_plan_out(so100, puck):
    """A grasp reachable within the URDF's limits is refused when the bounds forbid its poses."""
    lower, upper = planning_bounds(so100)
    lower[1] = upper[1] - 0.1  # shoulder_lift nearly fixed at its highest
    with pytest.raises(UnreachableGraspError, match="out of reach"):
        plan_grasp(so100, puck, standing_pose(puck, np.array([0.0, -0.2]), 0.0, TABLE_Z), np.zeros(6), lower, upper,
                   np.random.default_rng(1))


def test_motion_sides_follow_each_joints_direction():
    assert motion_sides({"a": 0.0, "b": 1.0, "c": 0.5}, {"a": 0.2, "b": 0.9, "c": 0.5}) == {"a": 1.0, "b": -1.0,
                                                                                            "c": 0.0}


@pytest.mark.parametrize("argv, says", [
    (["grasp", "nothing"], "unknown object 'nothing'"),
    (["grasp", "all"], "grasp one at a time"),
    (["grasp", "puck", "--timeout", "0"], "--timeout must be positive"),
    (["grasp", "puck", "--robot", "nobody"], "nobody"),
])
def test_user_mistakes_exit_2_in_one_line(capsys, argv, says):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert says in err and "\n" not in err and "Traceback" not in err


def test_an_object_not_seen_is_one_line(capsys):
    endpoint = free_endpoint()
    with zenoh.open(config("-l", endpoint)):
        assert main(["grasp", "puck", "--timeout", "0.5", "-e", endpoint]) == 1
    err = capsys.readouterr().err.strip()
    assert err == "fidex grasp: object puck not seen on fidex/so100/objects/puck within 0.5 s"


# ---------------------------------------------------------------- end to end on the simulated arm

SEED = 5
WAIT_S = 60


def truth(session) -> SimTruthMessage:
    replies = [r.ok for r in session.get(protocol.sim_truth_key("so100"), timeout=10) if r.ok is not None]
    assert replies, "the world gave no truth"
    return SimTruthMessage.from_json(replies[0].payload.to_bytes())


def wait_until_ready(session, children):
    """Until the estimator answers with offsets and publishes the puck (the command waits for every
    joint's offset itself)."""
    seen = []
    with session.declare_subscriber(protocol.object_key("so100", "puck"), lambda s: seen.append(s)):
        deadline = time.monotonic() + WAIT_S
        while not (seen and [r.ok for r in session.get(protocol.calibrate_key("so100"), timeout=5)
                             if r.ok is not None]):
            children.check()
            assert time.monotonic() < deadline, "the estimator never calibrated or never saw the puck"
            time.sleep(0.5)
    return ObjectMessage.from_json(seen[-1].payload.to_bytes())


@pytest.mark.integration
@pytest.mark.parametrize("extra", [[], ["--refine"]], ids=["calibration", "delta refinement"])
def test_the_grasp_lifts_the_puck_on_the_simulated_arm(tmp_path, extra):
    endpoint = free_endpoint()
    client = ["-m", "client", "-e", endpoint]
    children = Children(tmp_path / "logs")
    with zenoh.open(config("-m", "router", "-l", endpoint)) as session:
        try:
            children.start("world", ["sim", "--seed", str(SEED), "--objects", "puck", "--resolution", "1280x720",
                                     "--fps", "4", *client])
            children.start("actuator", ["actuate", "--backend", "sim-world", *client])
            children.start("estimator", ["serve", "--camera-source", "zenoh", "--objects", "puck", *client])
            seen = wait_until_ready(session, children)
            before = truth(session).base_T_object["puck"]
            started = time.monotonic()
            grasp = subprocess.run([sys.executable, "-m", "fidex.tools.cli", "grasp", "puck", "--timeout", "20",
                                    *extra, *client], cwd=REPO, capture_output=True, text=True, timeout=300)
            seconds = time.monotonic() - started
            children.check()
            final = truth(session)
            after = final.base_T_object["puck"]
        finally:
            children.stop()
    assert grasp.returncode == 0, grasp.stderr
    out = json.loads(grasp.stdout)
    rise = after[2, 3] - before[2, 3]
    used = np.array(out["base_T_object"])
    print(f"puck rose {rise * 1000:.1f} mm; seen {np.linalg.norm(seen.base_T_object[:3, 3] - before[:3, 3]) * 1000:.1f}"
          f" mm from the truth, used {np.linalg.norm(used[:3, 3] - before[:3, 3]) * 1000:.1f} mm; grasp took "
          f"{seconds:.1f} s\n{grasp.stderr}")
    assert rise >= 0.03
    assert out["holding"] and out["object"] == "puck" and set(out["plan_rad"]) == {"pre_grasp", "grasp", "lift"}
    assert (out["refinement"] is None) == (not extra)

"""Objects in the simulated world: they stand on the table where they were placed, their boards are
seen where their true pose puts them, and the jaw holds the puck through contact alone.

The grasp is planned with fidex's IK (fidex_graph.model.grasping) on a rigid, perfectly calibrated arm
whose servos still yield under load: each move is corrected from the true angles, as a perfect estimate
would correct it, so what is tested is the contact physics, not the calibration.
"""

import cv2
import numpy as np
import pytest

from fidex_graph.model.grasping import solve_grasp
from fidex_graph.model.meshes import load_link_meshes
from fidex_graph.model.objects import load_objects
from fidex_graph.model.transforms import invert, rotation_angle, transform_points
from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.detection import detect_markers, make_detector
from fidex.service.sim import ArmFaults, SceneStyle, SimWorld, SimWorldError
from fidex.service.sim.mjcf import surface_z
from fidex.service.sim.placement import in_view
from fidex_graph.model.objects import standing_pose
from fidex.service.sim.ramped_arm import RampedArm
from fidex.service.sim.world import CLEARANCE_M

SMALL_CAMERA = CameraIntrinsics.pinhole(450.0, 640, 360)
FULL_CAMERA = CameraIntrinsics.pinhole(900.0, 1280, 720)
PUCK_XY = np.array([0.0, -0.2])  # in front of the base, well within a top-down grasp's reach
OPEN_RAD = 1.0  # the jaw open ~85 mm at its tips: wide of the 56 mm puck
SQUEEZE_RAD = 0.3  # commanded jaw angle to close on the puck (it stops at ~0.6 rad): the servo pushes at its limit
LIFT_M = 0.05
FINGER_CLEARANCE_M = 0.004  # the descent plans the puck this far off the fixed finger: it comes down clear


def looking_down_at(base_p_target, height, tilt_rad=0.3):
    """base_T_camera `height` (m) above the target, tilted `tilt_rad` towards the base's -y, looking at it."""
    eye = base_p_target + height * np.array([0.0, -np.sin(tilt_rad), np.cos(tilt_rad)])
    z = (base_p_target - eye) / np.linalg.norm(base_p_target - eye)
    x = np.cross(z, (0.0, 1.0, 0.0))
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    out[:3, 3] = eye
    return out


@pytest.fixture(scope="module")
def objects(so100):
    return {spec.name: spec for spec in load_objects("all", so100)}


@pytest.fixture(scope="module")
def sampled(so100, objects):
    """A world whose objects stand where its rng put them, settled."""
    camera_pose = looking_down_at(np.array([0.0, -0.2, 0.0]), 0.7, tilt_rad=0.6)
    world = SimWorld(so100, np.random.default_rng(21), SMALL_CAMERA, camera_pose, style=SceneStyle.plain(),
                     objects=tuple(objects.values()), initial_angles=np.array([0.0, -2.0, 2.0, 1.2, 0.0, 0.0]))
    resting = world.settle()
    yield world, resting
    world.close()


# ---------------------------------------------------------------- placement and rest


def test_objects_come_to_rest_standing_on_the_table(sampled, objects):
    world, resting = sampled
    assert resting
    assert np.max(np.abs(world._data.qvel)) < 1e-3
    poses = world.base_T_objects()
    assert set(poses) == set(objects)
    for name, pose in poses.items():
        assert pose[2, 3] == pytest.approx(surface_z(world.robot) + objects[name].shape.height / 2, abs=1e-3), name
        assert pose[:3, 2] @ (0.0, 0.0, 1.0) > np.cos(np.radians(0.5)), name  # upright


def test_placements_are_in_view_clear_of_each_other_and_graspable(sampled, objects):
    world, _ = sampled
    poses = world.base_T_objects()
    for name, pose in poses.items():
        spec = objects[name]
        assert in_view(spec, pose, world.camera, world.base_T_camera), name
        assert solve_grasp(world.robot, pose @ spec.grasp.object_T_grasp, spec.grasp.width, np.zeros(6),
                           rng=np.random.default_rng(0)).converged, name
    # footprints (circumscribed discs) apart by the clearance
    reach = {name: np.linalg.norm(spec.shape.extents[:2]) / 2 for name, spec in objects.items()}
    gap = np.linalg.norm(poses["puck"][:2, 3] - poses["cube"][:2, 3]) - reach["puck"] - reach["cube"]
    assert gap > CLEARANCE_M - 0.02  # the cube's corners need not point at the puck: discs overstate it by 8 mm


def test_objects_need_a_table(so100, objects):
    with pytest.raises(SimWorldError, match="table"):
        SimWorld(so100, np.random.default_rng(0), SMALL_CAMERA, np.eye(4), upside_down=True,
                 objects=(objects["puck"],))


# ---------------------------------------------------------------- boards


@pytest.fixture(scope="module")
def seen(so100, objects):
    """Both objects placed by hand under a camera 0.45 m above them, the arm folded away; one render."""
    table = surface_z(so100)
    poses = {"puck": standing_pose(objects["puck"], np.array([-0.04, -0.2]), 0.4, table),
             "cube": standing_pose(objects["cube"], np.array([0.05, -0.19]), -0.5, table)}
    camera_pose = looking_down_at(np.array([0.0, -0.2, 0.0]), 0.45)
    with SimWorld(so100, np.random.default_rng(22), FULL_CAMERA, camera_pose, faults=ArmFaults.none(6),
                  style=SceneStyle.plain(), objects=tuple(objects.values()), object_poses=poses,
                  initial_angles=np.array([2.0, -3.0, 3.0, 0.0, 0.0, 0.0])) as world:
        world.settle()
        yield world, world.render()


def test_object_boards_are_detected_with_the_objects_ids(seen, objects):
    """Every top-board marker is found, and every object marker found lies where its object's true pose
    projects it (the detector reports the arm's markers too: they are not an object's)."""
    world, image = seen
    truth, camera_T_base = world.base_T_objects(), invert(world.base_T_camera)
    for name, spec in objects.items():
        found = {d.marker_id: d.corners for d in detect_markers(make_detector(spec.fiducials), image)}
        assert set(spec.boards[0].ids) <= set(found), name  # the top board, face up under the camera
        checked = 0
        for board in spec.boards:
            camera_p = transform_points(camera_T_base @ truth[name] @ board.link_T_board,
                                        board.marker_corners().reshape(-1, 3)).reshape(-1, 4, 3)
            for marker_id, corners in zip(board.ids, camera_p):
                if marker_id in found:
                    projected = corners @ world.camera.camera_matrix.T
                    projected = projected[:, :2] / projected[:, 2:]
                    assert np.abs(found[marker_id] - projected).max() < 2.0, (name, marker_id)
                    checked += 1
        assert checked >= len(spec.boards[0].ids)


def test_a_pnp_of_each_top_board_agrees_with_the_true_pose(seen, objects):
    """Measured: 7 mm farther along the line of sight at 0.44 m (the detector's inward corner bias), 2.5 mm
    across it, 0.1-0.2 deg."""
    world, image = seen
    truth = world.base_T_objects()
    for name, spec in objects.items():
        top = spec.boards[0]
        corners = {d.marker_id: d.corners for d in detect_markers(make_detector(spec.fiducials), image)}
        object_p = transform_points(top.link_T_board, top.marker_corners().reshape(-1, 3)).reshape(-1, 4, 3)
        ids = [i for i in top.ids if i in corners]
        ok, rvec, tvec = cv2.solvePnP(np.concatenate([object_p[top.ids.index(i)] for i in ids]),
                                      np.concatenate([corners[i] for i in ids]).astype(np.float64),
                                      world.camera.camera_matrix, world.camera.distortion, flags=cv2.SOLVEPNP_IPPE)
        assert ok
        camera_T_object = np.eye(4)
        camera_T_object[:3, :3], camera_T_object[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
        estimate = world.base_T_camera @ camera_T_object
        error = estimate[:3, 3] - truth[name][:3, 3]
        sight = truth[name][:3, 3] - world.base_T_camera[:3, 3]
        distance = np.linalg.norm(sight)
        along = error @ sight / distance
        # The detector puts corners ~0.5-1 px inward (FACTS.md): the board looks smaller, so farther, by ~1.5 %.
        assert 0 < along < 0.025 * distance, name
        assert np.linalg.norm(error - along * sight / distance) < 0.003, name
        assert np.degrees(rotation_angle(estimate[:3, :3].T @ truth[name][:3, :3])) < 1.0, name


# ---------------------------------------------------------------- grasping through contact


class Hand:
    """The world's arm moved through a ramped setpoint, each move corrected from the true angles."""

    CORRECTIONS = 3

    def __init__(self, world):
        self.world, self.arm = world, RampedArm(world, speed_rad_s=1.0)
        self.names = world.robot.model.joint_names
        self.jaw = world.robot.model.joint_index(world.robot.facts.gripper_joint)

    def move(self, angles):
        angles = np.asarray(angles, float)
        arm_joints = np.arange(len(angles)) != self.jaw  # the jaw is left to its servo: it stops on the object
        command = angles.copy()
        for _ in range(self.CORRECTIONS + 1):
            self.arm.command(dict(zip(self.names, command.tolist())))
            self.arm.settle()
            command[arm_joints] += (angles - self.world.link_angles())[arm_joints]

    def heights(self):
        """(puck z, gripper z) in the base frame (m)."""
        return self.world.base_T_objects()["puck"][2, 3], self.world.base_T_links()["gripper"][2, 3]


def grasp_and_lift(so100, puck, close: bool):
    """Plan a top-down grasp of the puck with the IK, go above it, descend, close the jaw (or leave it
    open), lift LIFT_M and hold 1 s; the puck's and the gripper's rise (m), and the puck in the gripper frame."""
    base_T_puck = standing_pose(puck, PUCK_XY, 0.3, surface_z(so100))
    with SimWorld(so100, np.random.default_rng(23), SMALL_CAMERA, np.eye(4), faults=ArmFaults.none(6),
                  style=SceneStyle.plain(), objects=(puck,), object_poses={"puck": base_T_puck}) as world:
        hand = Hand(world)
        rng = np.random.default_rng(24)
        base_T_grasp = base_T_puck @ puck.grasp.object_T_grasp
        width = puck.grasp.width + 2 * FINGER_CLEARANCE_M

        def plan(start, standoff_m):
            result = solve_grasp(so100, base_T_grasp, width, start, rng=rng, standoff_m=standoff_m)
            assert result.converged
            return result.angles

        opened = np.zeros(6)
        opened[hand.jaw] = OPEN_RAD
        above = plan(opened, LIFT_M)
        hand.move(above)
        at = plan(above, 0.0)
        hand.move(at)
        if close:
            at[hand.jaw] = SQUEEZE_RAD
            hand.move(at)
        puck_before, gripper_before = hand.heights()
        base_T_gripper = world.base_T_links()["gripper"]
        gripper_p_puck = (invert(base_T_gripper) @ world.base_T_objects()["puck"])[:3, 3]
        lifted = plan(at, LIFT_M)
        lifted[hand.jaw] = at[hand.jaw]
        hand.move(lifted)
        world.step(1.0)
        puck_after, gripper_after = hand.heights()
        return puck_after - puck_before, gripper_after - gripper_before, gripper_p_puck


def test_the_closed_jaw_lifts_the_puck_through_contact(so100, objects):
    puck_rise, gripper_rise, gripper_p_puck = grasp_and_lift(so100, objects["puck"], close=True)
    assert gripper_rise > 0.035  # the arm rose (the squeeze lifts it a few mm off the plan before)
    assert abs(puck_rise - gripper_rise) < 0.01  # the puck went with it, held
    # held where robot.toml's [fingers] says an object 56 mm across sits, within the fingers' rounding
    np.testing.assert_allclose(gripper_p_puck, so100.facts.fingers.link_p_grasp(objects["puck"].grasp.width),
                               atol=0.008)


def test_an_open_jaw_lifts_without_the_puck(so100, objects):
    puck_rise, gripper_rise, _ = grasp_and_lift(so100, objects["puck"], close=False)
    assert gripper_rise > 0.04
    assert abs(puck_rise) < 0.002  # still on the table


# ---------------------------------------------------------------- the fingers


def test_robot_toml_fingers_match_the_meshes(so100):
    """[fingers] again from the meshes: the fixed finger's innermost face lies on `finger`'s plane across
    the closing axis, and its tip lies 10-11 mm past the holding depth."""
    fingers = so100.facts.fingers
    meshes = load_link_meshes(so100)
    fixed = meshes[fingers.link]
    # along the closing axis, the fixed finger's inner face: its vertices nearest the moving finger, below the root
    depth = fixed.vertices @ fingers.approach
    finger_vertices = fixed.vertices[depth > fingers.fingers_from_m]
    inner = np.max(finger_vertices @ fingers.closing)
    assert inner == pytest.approx(fingers.link_p_finger @ fingers.closing, abs=2e-4)
    tip = depth.max()
    assert 0.010 < tip - fingers.link_p_finger @ fingers.approach < 0.011


# ---------------------------------------------------------------- fidex sim --objects


def test_fidex_sim_refuses_an_unknown_object_in_one_line(capsys):
    from fidex.tools.cli import main

    assert main(["sim", "--objects", "puck,nope"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("fidex sim: unknown object 'nope'")

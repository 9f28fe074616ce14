"""The simulated SO-100 world against what can be derived without it: RobotModel's kinematics, the
encoder convention, the physics of a servo holding a load, projected board geometry, and fidex's
own detector and estimator on its images.

One 1280x720 (f = 900 px) world is posed by hand so that every board faces the camera; the other
worlds are small (640x360, f = 450 px) and render little.
"""

from dataclasses import replace

import cv2
import numpy as np
import pytest
import trimesh

from fidex_graph.vision.camera import CameraIntrinsics
from fidex_graph.vision.detection import detect_markers, make_detector
from fidex_graph.solve.pipeline import FramePipeline
from fidex_graph.model.robots import load_robot
from fidex_graph.synthetic.scenes import Scene, project_corners
from fidex_graph.model.transforms import invert
from fidex.service.sim import ArmFaults, SceneStyle, ServoModel, SimWorld, SimWorldError, sample_world
from fidex.service.sim.camera import SimCameraError, fovy_deg
from fidex.service.sim.faults import quantise
from fidex.service.sim.mjcf import mass_properties
from fidex.service.sim.textures import board_texture

SMALL_CAMERA = CameraIntrinsics.pinhole(450.0, 640, 360)
FULL_CAMERA = CameraIntrinsics.pinhole(900.0, 1280, 720)
# A pose and camera, found by search, at which all seven boards face the camera and fidex's detector
# finds markers on each: arm raised and bent, gripper rolled towards the camera and opened so the
# jaw board turns towards it too; the camera 0.6 m away on the base's -x side, 45 deg up.
ALL_BOARDS_ANGLES = np.array([0.0, -1.4, 1.5, 0.7, 1.1, 1.6])
ALL_BOARDS_LOOK_AT = np.array([0.0, -0.12, 0.1])
ALL_BOARDS_EYE = ALL_BOARDS_LOOK_AT + 0.6 * np.array([-np.cos(np.pi / 4), 0.0, np.sin(np.pi / 4)])
HORIZONTAL = np.zeros(6)  # the zero pose holds the arm straight out, level: shoulder_lift's worst load


def looking_at(base_p_eye, base_p_target):
    """base_T_camera (OpenCV frame) at the eye, looking at the target, base z up in the image."""
    z = base_p_target - base_p_eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    out = np.eye(4)
    out[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    out[:3, 3] = base_p_eye
    return out


def hold(world, angles):
    """Command the calibrated targets that put the motors at `angles` (rad) and let the arm settle."""
    targets = np.asarray(angles) - world.faults.offsets_rad
    world.command(dict(zip(world.robot.model.joint_names, targets.tolist())))
    assert world.settle()
    return targets


@pytest.fixture(scope="module")
def posed(so100):
    """The all-boards world at rest, with sampled faults and scene, and its renders.

    The sensor is left perfect here: these tests check geometry, not the detector's noise tolerance.
    """
    rng = np.random.default_rng(0)
    faults = ArmFaults.sample(rng, so100.model.joint_names, so100.facts.gripper_joint)
    style = replace(SceneStyle.sample(rng), blur_sigma_px=0.0, noise_std=0.0)
    world = SimWorld(so100, rng, FULL_CAMERA, looking_at(ALL_BOARDS_EYE, ALL_BOARDS_LOOK_AT), faults=faults,
                     style=style, initial_angles=ALL_BOARDS_ANGLES)
    hold(world, ALL_BOARDS_ANGLES)
    renders = {"image": world.render(), "segmentation": world.render_segmentation(), "depth": world.render_depth(),
               "boards": world.render_boards_seen()}
    yield world, renders
    world.close()


def camera_T_boards(world):
    camera_T_base = invert(world.base_T_camera)
    poses = world.robot.model.link_poses(world.link_angles())
    return {board.name: camera_T_base @ poses[board.link] @ board.link_T_board for board in world.robot.spec.boards}


def centre_pixel(camera_T_board):
    u, v, w = FULL_CAMERA.camera_matrix @ camera_T_board[:3, 3]
    return int(round(v / w)), int(round(u / w))


# ---------------------------------------------------------------- model


def test_link_poses_match_the_robot_model(so100):
    rng = np.random.default_rng(1)
    with SimWorld(so100, rng, SMALL_CAMERA, np.eye(4),
                  faults=ArmFaults.sample(rng, so100.model.joint_names, so100.facts.gripper_joint),
                  style=SceneStyle.plain()) as world:
        for _ in range(5):
            angles = rng.uniform(so100.model.lower, so100.model.upper)
            expected, actual = so100.model.link_poses(angles), world.base_T_links_at(angles)
            for link in so100.model.links:
                np.testing.assert_allclose(actual[link][:3, 3], expected[link][:3, 3], atol=1e-6)
                np.testing.assert_allclose(actual[link][:3, :3], expected[link][:3, :3], atol=1e-6)
        hold(world, HORIZONTAL)
        expected, actual = so100.model.link_poses(world.link_angles()), world.base_T_links()
        for link in so100.model.links:  # with the play taken up: link angle = motor + play
            np.testing.assert_allclose(actual[link], expected[link], atol=1e-6)


def test_the_so101_world_places_every_link_and_its_tool_frame():
    """The SO-101's fixed gripper frame is a body welded to gripper_link; every link, it included,
    is where RobotModel puts it, and the detector finds its boards in a sampled world."""
    so101 = load_robot("so101")
    rng = np.random.default_rng(6)
    with sample_world(so101, rng, FULL_CAMERA) as world:
        for _ in range(3):
            angles = rng.uniform(so101.model.lower, so101.model.upper)
            expected, actual = so101.model.link_poses(angles), world.base_T_links_at(angles)
            assert set(actual) == set(so101.model.links)
            for link in so101.model.links:
                np.testing.assert_allclose(actual[link], expected[link], atol=1e-6, err_msg=link)
        seen = {d.marker_id for d in detect_markers(make_detector(so101.spec), world.render())}
        assert seen & set(so101.spec.board("base").ids)


def test_encoders_read_the_quantised_motor_minus_the_offset(so100):
    with sample_world(so100, np.random.default_rng(2), SMALL_CAMERA) as world:
        servo, faults = world.servo, world.faults
        motor, link = world.motor_angles(), world.link_angles()
        readings = np.array([world.encoder_readings()[name] for name in so100.model.joint_names])
        np.testing.assert_allclose(readings, quantise(motor, servo) - faults.offsets_rad, atol=1e-12)
        assert np.all(np.abs(link - motor) <= faults.backlash_rad + 1e-5)
        # the project's convention, true = reading + offset, holds up to the play and half a tick
        assert np.all(np.abs(link - (readings + faults.offsets_rad)) <= faults.backlash_rad + servo.tick_rad / 2 + 1e-5)
        assert world.true_offsets == dict(zip(so100.model.joint_names, faults.offsets_rad.tolist()))


def test_gravity_sags_a_loaded_joint_through_the_play_and_the_controller(so100):
    rng = np.random.default_rng(3)
    offsets = ArmFaults.sample(rng, so100.model.joint_names, so100.facts.gripper_joint).offsets_rad
    faults = ArmFaults(np.radians(np.full(6, 0.75)), offsets)
    servo = ServoModel()
    lift = so100.model.joint_index("shoulder_lift")
    sag_side = {}
    for upside_down in (False, True):
        with SimWorld(so100, rng, SMALL_CAMERA, np.eye(4), faults=faults, style=SceneStyle.plain(),
                      upside_down=upside_down) as world:
            targets = hold(world, HORIZONTAL)
            play = world.link_angles()[lift] - world.motor_angles()[lift]
            deflection = world.motor_angles()[lift] - (targets[lift] + offsets[lift])
            # the link rests on the end of the play...
            assert 0.99 * faults.backlash_rad[lift] < abs(play) <= faults.backlash_rad[lift] + 1e-5
            # ...and the motor yields to the same side, no further than the torque limit allows
            assert np.sign(deflection) == np.sign(play)
            assert np.radians(1.0) < abs(deflection) < servo.force_limit / servo.kp
            # the encoder sees the controller's yield but not the play
            reading = world.encoder_readings()["shoulder_lift"]
            assert abs(reading - targets[lift] - deflection) <= servo.tick_rad / 2 + 1e-12
            sag_side[upside_down] = np.sign(play)
    assert sag_side[False] == -sag_side[True]  # hanging from a ceiling, gravity pulls the other way


def test_a_seed_fixes_the_world(so100):
    def snapshot(seed):
        with sample_world(so100, np.random.default_rng(seed), SMALL_CAMERA) as world:
            return world.link_angles(), world.encoder_readings(), world.render()

    first, again, other = snapshot(4), snapshot(4), snapshot(5)
    np.testing.assert_array_equal(first[0], again[0])
    assert first[1] == again[1]
    np.testing.assert_array_equal(first[2], again[2])
    assert not np.allclose(first[0], other[0])


def test_commands_are_checked_and_clamped_to_the_limits(so100):
    faults = ArmFaults(np.zeros(6), np.radians([1.0, -2.0, 0.5, 0.0, 3.0, 20.0]))
    with SimWorld(so100, np.random.default_rng(6), SMALL_CAMERA, np.eye(4), faults=faults,
                  style=SceneStyle.plain()) as world:
        with pytest.raises(SimWorldError, match="elbow"):
            world.command({"elbow": 0.0})
        taken = world.command({"gripper": 10.0, "wrist_flex": 0.3})
        gripper = so100.model.joint_index("gripper")
        assert taken["gripper"] == pytest.approx(so100.model.upper[gripper] - faults.offsets_rad[gripper])
        assert taken["wrist_flex"] == pytest.approx(0.3)


def test_only_a_centred_undistorted_square_pixel_pinhole_is_rendered():
    assert fovy_deg(FULL_CAMERA) == pytest.approx(np.degrees(2 * np.arctan(360 / 900)))
    shifted = FULL_CAMERA.camera_matrix.copy()
    shifted[0, 2] += 0.5
    for camera in (CameraIntrinsics(shifted, np.zeros(0), 1280, 720),
                   CameraIntrinsics(FULL_CAMERA.camera_matrix, np.array([0.1, 0, 0, 0, 0]), 1280, 720)):
        with pytest.raises(SimCameraError):
            fovy_deg(camera)


def test_mass_properties_add_parts_about_their_common_centre():
    near, far = trimesh.creation.box((0.1, 0.1, 0.1)), trimesh.creation.box((0.1, 0.1, 0.1))
    far.apply_translation((0.2, 0.0, 0.0))
    mass, centre, inertia = mass_properties([(near, 1000.0), (far, 3000.0)])  # 1 kg and 3 kg
    assert mass == pytest.approx(4.0)
    np.testing.assert_allclose(centre, (0.15, 0.0, 0.0), atol=1e-12)
    own = 4.0 * 0.02 / 12  # each cube about its centre: m (a^2 + a^2) / 12
    np.testing.assert_allclose(inertia, np.diag([own, own + 0.03, own + 0.03]), atol=1e-12)  # 1 * 0.15^2 + 3 * 0.05^2


def test_board_textures_print_the_spec(so100):
    for board in so100.spec.boards:
        texture = board_texture(board, so100.spec.dictionary, ink_level=0.05)
        assert texture.placement_error_m < 1e-9  # the SO-100's gaps are whole texels
        rows, cols = texture.image.shape
        # texture pixel (col, row) centre -> board (x, y): through the outline corners' texture coordinates
        u0, v0 = texture.texcoords[0]
        scale = np.array([cols, rows]) * texture.texel_m
        corners, ids, _ = cv2.aruco.ArucoDetector(so100.spec.dictionary).detectMarkers(texture.image)
        assert sorted(ids.ravel()) == sorted(board.ids)
        expected = {marker_id: c[:, :2] for marker_id, c in zip(board.ids, board.marker_corners())}
        for marker_id, found in zip(ids.ravel(), corners):
            pixels = found.reshape(4, 2) + 0.5  # pixel centres to texture coordinates (texels)
            board_xy = (pixels / np.array([cols, rows]) - (u0, v0)) * scale * (1, -1) + board.outline_corners()[0, :2]
            np.testing.assert_allclose(board_xy, expected[marker_id], atol=1.5 * texture.texel_m)


# ---------------------------------------------------------------- rendering


def test_detector_finds_the_right_ids_where_the_kinematics_puts_them(posed):
    world, renders = posed
    truth = project_corners(world.robot, Scene(world.link_angles(), world.base_T_camera, world.camera))
    found = {m.marker_id: m.corners for m in detect_markers(make_detector(world.robot.spec), renders["image"])}
    assert set(found) <= set(truth)
    assert len(found) >= 0.8 * len(truth)
    offsets = np.array([found[i] - truth[i] for i in found])  # (M, 4, 2) px
    np.testing.assert_allclose(offsets.reshape(-1, 2).mean(axis=0), 0.0, atol=0.1)  # no half-pixel shift
    assert np.median(np.linalg.norm(offsets, axis=2)) < 1.3  # the detector's ~1 px inward bias, little else


def test_segmentation_labels_the_robot_and_nothing_else(posed):
    world, renders = posed
    labels, depth = renders["segmentation"], renders["depth"]
    assert labels.dtype == np.int32 and labels.shape == (720, 1280)
    assert set(np.unique(labels)) == set(range(-1, len(world.robot.model.links)))
    assert np.all(labels[[0, 0, -1, -1], [0, -1, 0, -1]] == -1)  # table and background at the image corners
    for board_name, camera_T_board in camera_T_boards(world).items():
        row, col = centre_pixel(camera_T_board)
        if abs(depth[row, col] - camera_T_board[2, 3]) < 0.002:  # the board's own surface is seen there
            assert labels[row, col] == world.robot.model.links.index(world.robot.spec.board(board_name).link)


def test_boards_seen_name_each_board_where_its_own_surface_is_seen(posed):
    world, renders = posed
    boards, labels, depth = renders["boards"], renders["segmentation"], renders["depth"]
    spec, links = world.robot.spec, world.robot.model.links
    assert boards.dtype == np.int32 and boards.shape == (720, 1280)
    assert set(np.unique(boards)) == set(range(-1, len(spec.boards)))
    for index, board in enumerate(spec.boards):  # a board's pixels are its link's in the segmentation
        assert np.all(labels[boards == index] == links.index(board.link))
    checked = 0
    for index, (board_name, camera_T_board) in enumerate(camera_T_boards(world).items()):
        row, col = centre_pixel(camera_T_board)
        if abs(depth[row, col] - camera_T_board[2, 3]) < 0.002:
            assert boards[row, col] == index, board_name
            checked += 1
    assert checked >= 5
    links_only = (labels >= 0) & (boards < 0)  # link meshes, not boards
    assert links_only.sum() > 1000


def test_robot_mask_at_the_true_state_reproduces_the_segmentation(posed):
    world, renders = posed
    seen = renders["segmentation"] >= 0

    def iou(angles):
        mask = world.render_robot_mask_at(angles, world.base_T_camera)
        return (mask & seen).sum() / (mask | seen).sum()

    assert iou(world.link_angles()) > 0.98
    bent = world.link_angles() + np.radians([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    assert iou(bent) < 0.95


def test_depth_at_each_board_centre_is_its_camera_z(posed):
    world, renders = posed
    checked = 0
    for board_name, camera_T_board in camera_T_boards(world).items():
        to_camera = -camera_T_board[:3, 3] / np.linalg.norm(camera_T_board[:3, 3])
        if camera_T_board[:3, 2] @ to_camera < 0.3:  # nearly edge-on: the pixel may miss the board
            continue
        row, col = centre_pixel(camera_T_board)
        assert renders["depth"][row, col] == pytest.approx(camera_T_board[2, 3], abs=0.002), board_name
        checked += 1
    assert checked >= 5


def test_the_estimator_recovers_the_link_angles_from_a_rendered_frame(posed):
    world, renders = posed
    result = FramePipeline(world.robot, world.camera).process(renders["image"], world.encoder_readings())
    estimate = result.estimate
    assert set(estimate.boards) == {board.name for board in world.robot.spec.boards}
    estimated = np.array([estimate.joints[name] for name in world.robot.model.joint_names])
    np.testing.assert_allclose(estimated, world.link_angles(), atol=np.radians(0.5))

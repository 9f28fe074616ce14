"""The rebuilt reference method: exact on clean corners, and its known failure without the base board."""

import numpy as np
from corner_scenes import corner_frame, frame_where, sees_every_link

from fidex.tools.bench.baseline import ReferenceMethod, kinematic_mjcf


def test_kinematic_model_matches_our_forward_kinematics(so100):
    import mujoco
    model = so100.model
    mj = mujoco.MjModel.from_xml_string(kinematic_mjcf(model))
    data = mujoco.MjData(mj)
    angles = np.random.default_rng(2).uniform(-1, 1, 6)
    data.qpos[:] = angles
    mujoco.mj_kinematics(mj, data)
    poses = model.link_poses(angles)
    for link in model.links:
        body = mujoco.mj_name2id(mj, mujoco.mjtObj.mjOBJ_BODY, link)
        np.testing.assert_allclose(data.xpos[body], poses[link][:3, 3], atol=1e-9)
        np.testing.assert_allclose(data.xmat[body].reshape(3, 3), poses[link][:3, :3], atol=1e-9)
    # Ranges in radians (MJCF reads degrees unless told otherwise).
    np.testing.assert_allclose(mj.jnt_range, np.stack([model.lower, model.upper], axis=1))


def test_noise_free_corners_are_recovered(so100):
    frame = frame_where(so100, sees_every_link)
    result = ReferenceMethod(so100.model).estimate(frame.observations, frame.scene.camera.camera_matrix,
                                                   start_angles=frame.scene.angles + 0.05)
    assert result.ok
    np.testing.assert_allclose(result.angles, frame.scene.angles, atol=1e-4)
    np.testing.assert_allclose(result.base_T_camera, frame.scene.base_T_camera, atol=1e-6)


def test_needs_the_base_board(so100):
    frame = corner_frame(so100, 1, hidden_boards=("base",))
    result = ReferenceMethod(so100.model).estimate(frame.observations, frame.scene.camera.camera_matrix)
    assert not result.ok and result.reason == "no base board"

"""RobotModel against the SO-100 kinematics table (MuJoCo Menagerie trs_so_arm100, FACTS.md).

The reference forward kinematics below is written straight from the table — child position,
rotation at zero (quaternion w x y z or an elementary rotation), rotation axis — with its own
elementary rotations, so it shares no code with RobotModel. Our zero and sign are Menagerie's,
so no angle offset appears anywhere here.
"""

import numpy as np
import pytest

from fidex_graph.model.robot_model import RobotModel, RobotModelError
from fidex_graph.model.robots import load_robot

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
LINKS = ("base", "shoulder", "upper_arm", "lower_arm", "wrist", "gripper", "jaw")
MENAGERIE_HOME = np.array([0.0, -1.57079, 1.57079, 1.57079, -1.57079, 0.0])
MENAGERIE_RANGES = [(-2.2, 2.2), (-3.14158, 0.2), (0.0, 3.14158), (-2.0, 1.8), (-3.14158, 3.14158), (-0.2, 2.0)]
REFERENCE_CODE_RANGES = [(-1.92, 1.92), (-3.55, 0.174), (-0.174, 3.15), (-2.0, 1.8), (-2.79, 2.79), (-0.2, 1.75)]
UNION_LOWER = np.minimum([r[0] for r in MENAGERIE_RANGES], [r[0] for r in REFERENCE_CODE_RANGES])
UNION_UPPER = np.maximum([r[1] for r in MENAGERIE_RANGES], [r[1] for r in REFERENCE_CODE_RANGES])


def rot_x(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rot_y(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def quat_wxyz(w, x, y, z):
    """Rotation matrix of a (normalised, as MuJoCo does) quaternion."""
    w, x, y, z = np.array([w, x, y, z]) / np.linalg.norm([w, x, y, z])
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# (child link, parent link, position in parent (m), rotation at zero, rotation about the axis)
TABLE = [
    ("shoulder", "base", (0, -0.0452, 0.0165), quat_wxyz(0.707105, 0.707108, 0, 0), rot_y),
    ("upper_arm", "shoulder", (0, 0.1025, 0.0306), rot_x(1.57079), rot_x),
    ("lower_arm", "upper_arm", (0, 0.11257, 0.028), rot_x(-1.57079), rot_x),
    ("wrist", "lower_arm", (0, 0.0052, 0.1349), rot_x(-1.57079), rot_x),
    ("gripper", "wrist", (0, -0.0601, 0), rot_y(1.57079), rot_y),
    ("jaw", "gripper", (-0.0202, -0.0244, 0), quat_wxyz(1.35e-11, -3.67e-06, 1, -3.67e-06), rot_z),
]


def reference_link_poses(angles):
    """base_T_link (4x4, m) for every link, from TABLE alone."""
    poses = {"base": np.eye(4)}
    for (child, parent, position, rotation_zero, about_axis), angle in zip(TABLE, angles):
        parent_T_child = np.eye(4)
        parent_T_child[:3, :3] = rotation_zero @ about_axis(angle)
        parent_T_child[:3, 3] = position
        poses[child] = poses[parent] @ parent_T_child
    return poses


@pytest.fixture(scope="module")
def model() -> RobotModel:
    return load_robot("so100").model


def random_angles(rng, count):
    """Joint angles (count, 6) in rad, uniform within the expected limits."""
    return rng.uniform(UNION_LOWER, UNION_UPPER, size=(count, 6))


# Zero, Menagerie's "home" keyframe, and ten random configurations inside the limits.
CONFIGURATIONS = {"zero": np.zeros(6), "menagerie_home": MENAGERIE_HOME} | {
    f"random{i}": angles for i, angles in enumerate(random_angles(np.random.default_rng(20250117), 10))}


@pytest.mark.parametrize("angles", CONFIGURATIONS.values(), ids=CONFIGURATIONS.keys())
def test_forward_kinematics_matches_table(model, angles):
    poses = model.link_poses(angles)
    expected = reference_link_poses(angles)
    assert set(poses) == set(LINKS)
    for link in LINKS:
        np.testing.assert_allclose(poses[link][:3, 3], expected[link][:3, 3], atol=1e-6, err_msg=f"{link} origin")
        np.testing.assert_allclose(poses[link][:3, :3], expected[link][:3, :3], atol=1e-6,
                                   err_msg=f"{link} orientation")
        np.testing.assert_array_equal(poses[link][3], [0, 0, 0, 1])


def test_batch_forward_kinematics_matches_table(model):
    angles = np.array(list(CONFIGURATIONS.values()))
    poses = model.batch_link_poses(angles)
    for link in LINKS:
        assert poses[link].shape == (len(angles), 4, 4)
        expected = np.array([reference_link_poses(a)[link] for a in angles])
        np.testing.assert_allclose(poses[link], expected, atol=1e-6, err_msg=link)


def test_forward_kinematics_moves_with_every_joint(model):
    """Each joint changes exactly the links beyond it (guards against a table that ignores angles)."""
    zero = model.link_poses(np.zeros(6))
    for index, joint in enumerate(JOINTS):
        angles = np.zeros(6)
        angles[index] = 0.3
        moved = model.link_poses(angles)
        for link_index, link in enumerate(LINKS):
            changed = not np.allclose(moved[link], zero[link], atol=1e-9)
            assert changed == (link_index > index), f"{joint} moving {link}"


def test_point_in_base(model):
    angles = MENAGERIE_HOME
    gripper_p = np.array([0.015, -0.08, 0.0])
    base_T_gripper = reference_link_poses(angles)["gripper"]
    expected = base_T_gripper[:3, :3] @ gripper_p + base_T_gripper[:3, 3]
    np.testing.assert_allclose(model.point_in_base(angles, "gripper", gripper_p), expected, atol=1e-6)


def test_pan_axis_is_the_base_vertical(model):
    """Rx(pi/2) takes the shoulder's y axis to the base's z: shoulder_pan turns about the vertical
    through (0, -0.0452) m, whatever the pan angle."""
    for pan in (0.0, 1.0):
        kinematics = model.kinematics(np.array([pan, 0, 0, 0, 0, 0]))
        np.testing.assert_allclose(kinematics.base_axes[0], (0, 0, 1), atol=1e-5)
        np.testing.assert_allclose(kinematics.base_origins[0], (0, -0.0452, 0.0165), atol=1e-12)


def base_points(model, angles, link, link_p):
    """Points (N, 3) fixed to `link` in the base frame (m), through the model's FK."""
    base_T_link = model.link_poses(angles)[link]
    return link_p @ base_T_link[:3, :3].T + base_T_link[:3, 3]


def test_point_jacobian_matches_central_difference(model):
    rng = np.random.default_rng(7)
    step = 1e-6
    for angles in random_angles(rng, 3):
        kinematics = model.kinematics(angles)
        for link in LINKS:
            np.testing.assert_allclose(kinematics.base_T_link[link], model.link_poses(angles)[link], atol=1e-12)
            link_p = rng.uniform(-0.1, 0.1, size=(4, 3))
            depends = np.tile(model.depends_on(link), (len(link_p), 1))
            analytic = kinematics.point_jacobian(base_points(model, angles, link, link_p), depends)
            assert analytic.shape == (4, 3, 6)
            for joint in range(6):
                plus, minus = angles.copy(), angles.copy()
                plus[joint] += step
                minus[joint] -= step
                difference = base_points(model, plus, link, link_p) - base_points(model, minus, link, link_p)
                numeric = difference / (2 * step)
                np.testing.assert_allclose(analytic[:, :, joint], numeric, atol=1e-8, err_msg=f"{link}, joint {joint}")


def test_base_twists_match_central_difference(model):
    """d base_T_link / d angle_j = hat(twist_j) base_T_link for every link joint j moves."""
    rng = np.random.default_rng(8)
    step = 1e-6
    for angles in random_angles(rng, 3):
        twists = model.kinematics(angles).base_twists()
        assert twists.shape == (6, 6)
        for joint in range(6):
            plus, minus = angles.copy(), angles.copy()
            plus[joint] += step
            minus[joint] -= step
            omega, velocity = twists[joint, :3], twists[joint, 3:]
            hat = np.zeros((4, 4))
            hat[:3, :3] = [[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]]
            hat[:3, 3] = velocity
            for link in LINKS[joint + 1:]:
                numeric = (model.link_poses(plus)[link] - model.link_poses(minus)[link]) / (2 * step)
                np.testing.assert_allclose(numeric, hat @ model.link_poses(angles)[link], atol=1e-8,
                                           err_msg=f"{link}, joint {joint}")


def test_joint_and_link_order(model):
    assert model.name == "so100"
    assert model.root == "base"
    assert model.joint_names == JOINTS
    assert model.links == LINKS
    assert [model.joint_index(name) for name in JOINTS] == list(range(6))
    assert [(j.parent, j.child) for j in model.joints] == list(zip(LINKS[:-1], LINKS[1:]))


def test_joints_to_and_depends_on(model):
    for depth, link in enumerate(LINKS):
        assert model.joints_to(link) == tuple(range(depth))
        np.testing.assert_array_equal(model.depends_on(link), np.arange(6) < depth)


def test_limits_cover_menagerie_and_the_real_arm(model):
    """Limits are the union of Menagerie's ranges and the wider ones the reference code uses."""
    np.testing.assert_allclose(model.lower, UNION_LOWER, atol=1e-12)
    np.testing.assert_allclose(model.upper, UNION_UPPER, atol=1e-12)
    assert model.lower[JOINTS.index("shoulder_lift")] < -3.5  # the folded rest pose
    assert np.all(model.lower <= MENAGERIE_HOME) and np.all(MENAGERIE_HOME <= model.upper)


def write_urdf(tmp_path, body):
    path = tmp_path / "robot.urdf"
    path.write_text(f'<?xml version="1.0"?><robot name="r">{body}</robot>')
    return path


def test_rejects_prismatic_joints(tmp_path):
    path = write_urdf(tmp_path, '<link name="a"/><link name="b"/>'
                      '<joint name="slide" type="prismatic"><parent link="a"/><child link="b"/>'
                      '<axis xyz="1 0 0"/><limit lower="0" upper="1" effort="1" velocity="1"/></joint>')
    with pytest.raises(RobotModelError, match="slide"):
        RobotModel.from_urdf(path)


@pytest.mark.parametrize("body, message", [
    ('<link name="a"/><link name="b"/><joint name="j" type="revolute"><child link="b"/></joint>',
     r"joint 'j' has no <parent link=\.\.\.>"),
    ('<link name="a"/><link name="b"/><joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
     '<origin xyz="1 2"/></joint>', r"joint 'j': <origin xyz> must be three finite numbers, not '1 2'"),
    ('<link name="a"/><link name="b"/><joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
     '<axis xyz="0 nan 1"/></joint>', r"<axis xyz> must be three finite numbers"),
    ('<link name="a"/><link name="b"/><joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
     '<limit lower="low"/></joint>', r"joint 'j': <limit lower> is not a number"),
    ('<link/>', r"a <link> has no name"),
])
def test_a_malformed_joint_is_one_line_naming_it(tmp_path, body, message):
    with pytest.raises(RobotModelError, match=message):
        RobotModel.from_urdf(write_urdf(tmp_path, body))


def test_a_file_that_is_not_a_robot_is_refused(tmp_path):
    path = tmp_path / "robot.urdf"
    path.write_text("<sdf/>")
    with pytest.raises(RobotModelError, match="root element is <sdf>"):
        RobotModel.from_urdf(path)


def test_the_estimator_starts_without_importing_the_meshes():
    """trimesh and yourdfpy (with scipy) take about a second to import: a restarted estimator
    must not wait for them (docs/reliability.md)."""
    import subprocess
    import sys

    code = ("import sys, fidex.tools.serve_command, fidex_graph.model; "
            "from fidex_graph.model.robots import load_robot; load_robot('so100'); "
            "print(sorted({'trimesh', 'yourdfpy', 'scipy'} & set(sys.modules)))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "[]"


def test_rejects_two_roots(tmp_path):
    path = write_urdf(tmp_path, '<link name="a"/><link name="b"/><link name="c"/>'
                      '<joint name="j" type="revolute"><parent link="a"/><child link="b"/>'
                      '<axis xyz="1 0 0"/><limit lower="0" upper="1" effort="1" velocity="1"/></joint>')
    with pytest.raises(RobotModelError, match="one root link"):
        RobotModel.from_urdf(path)


# A chain with fixed joints in every place a URDF puts them: a world link above the base, a mount
# between two revolute joints, a tool frame at the tip and a frame hung from another frame.
FIXED_JOINTS_URDF = (
    '<link name="world"/><link name="base"/><link name="arm"/><link name="mount"/><link name="hand"/>'
    '<link name="tool"/><link name="tip"/>'
    '<joint name="to_base" type="fixed"><parent link="world"/><child link="base"/>'
    '<origin xyz="0.1 -0.2 0.05" rpy="0 0 0.7"/></joint>'
    '<joint name="pan" type="revolute"><parent link="base"/><child link="arm"/>'
    '<origin xyz="0 0 0.1" rpy="0.3 0 0"/><axis xyz="0 0 1"/>'
    '<limit lower="-2" upper="2" effort="1" velocity="1"/></joint>'
    '<joint name="to_mount" type="fixed"><parent link="arm"/><child link="mount"/>'
    '<origin xyz="0.02 0.01 0.2" rpy="1.1 -0.4 0.2"/></joint>'
    '<joint name="lift" type="revolute"><parent link="mount"/><child link="hand"/>'
    '<origin xyz="0.05 0 0.03" rpy="0 0.5 0"/><axis xyz="1 0 0"/>'
    '<limit lower="-2" upper="2" effort="1" velocity="1"/></joint>'
    '<joint name="to_tool" type="fixed"><parent link="hand"/><child link="tool"/>'
    '<origin xyz="-0.0079 -0.0002 -0.098" rpy="0 3.14159 0"/></joint>'
    '<joint name="to_tip" type="fixed"><parent link="tool"/><child link="tip"/>'
    '<origin xyz="0 0 0.01" rpy="0.2 0 0"/></joint>')


def test_fixed_joints_fold_into_their_bodies(tmp_path):
    model = RobotModel.from_urdf(write_urdf(tmp_path, FIXED_JOINTS_URDF))
    assert model.joint_names == ("pan", "lift")
    assert model.root == "world"
    assert set(model.links) == {"world", "base", "arm", "mount", "hand", "tool", "tip"}
    assert [model.body_of(link) for link in ("base", "mount", "tool", "tip", "hand")] == \
        ["world", "arm", "hand", "hand", "hand"]
    assert [(j.parent, j.child) for j in model.joints] == [("world", "arm"), ("arm", "hand")]
    assert model.joints_to("tip") == (0, 1) and model.joints_to("base") == () and model.joints_to("mount") == (0,)
    np.testing.assert_array_equal(model.depends_on("mount"), [True, False])


def test_fixed_joints_keep_every_link_frame(tmp_path):
    """Every link's pose, fixed frames included, equals yourdfpy's own forward kinematics."""
    import yourdfpy

    path = write_urdf(tmp_path, FIXED_JOINTS_URDF)
    model = RobotModel.from_urdf(path)
    reference = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    rng = np.random.default_rng(11)
    angles = rng.uniform(-2, 2, (5, 2))
    batch = model.batch_link_poses(angles)
    for k, sample in enumerate(angles):
        reference.update_cfg(dict(zip(model.joint_names, sample)))
        poses = model.link_poses(sample)
        kinematics = model.kinematics(sample)
        for link in model.links:
            expected = reference.get_transform(link, "world")
            np.testing.assert_allclose(poses[link], expected, atol=1e-12, err_msg=link)
            np.testing.assert_allclose(batch[link][k], expected, atol=1e-12, err_msg=link)
            np.testing.assert_allclose(kinematics.base_T_link[link], expected, atol=1e-12, err_msg=link)


def test_point_jacobian_of_a_fixed_frame(tmp_path):
    model = RobotModel.from_urdf(write_urdf(tmp_path, FIXED_JOINTS_URDF))
    angles, step = np.array([0.4, -0.9]), 1e-6
    link_p = np.array([[0.01, 0.02, -0.03]])
    analytic = model.kinematics(angles).point_jacobian(base_points(model, angles, "tip", link_p),
                                                       model.depends_on("tip")[None, :])
    for joint in range(2):
        plus, minus = angles.copy(), angles.copy()
        plus[joint] += step
        minus[joint] -= step
        numeric = (base_points(model, plus, "tip", link_p) - base_points(model, minus, "tip", link_p)) / (2 * step)
        np.testing.assert_allclose(analytic[:, :, joint], numeric, atol=1e-8)
    assert all(np.allclose(model.link_poses(angles)[link],
                           model.link_poses(angles)[model.body_of(link)] @ model.body_T_link(link))
               for link in model.links)

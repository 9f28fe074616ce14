"""robot.toml: the shipped robots' facts, and one clear error per kind of mistake."""

import tomllib

import numpy as np
import pytest

from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.model.robot_facts import RobotFactsError, parse_robot_facts
from fidex_graph.model.robots import UnknownRobotError, load_robot


def so100_facts_data():
    return tomllib.loads((load_robot("so100").folder / "robot.toml").read_text())


def test_the_so100_facts_are_the_published_numbers(so100):
    facts = so100.facts
    assert facts.gripper_joint == "gripper"
    assert facts.end_effector_link == "gripper"
    np.testing.assert_array_equal(facts.link_p_end_effector, [0.015, -0.08, 0.0])
    assert facts.motor_ids == dict(zip(so100.model.joint_names, range(1, 7)))
    assert facts.offset_prior_sigma_rad == (0.1, 0.1, 0.1, 0.1, 0.1, 0.8)
    # wrist_roll's +-pi is clipped to the URDF's +-3.14158
    np.testing.assert_allclose(facts.working_lower_rad, [-1.9, -3.4, 0.0, -1.8, -3.14158, 0.0])
    np.testing.assert_allclose(facts.working_upper_rad, [1.9, 0.1, 3.1, 1.7, 3.14158, 1.5])
    assert EstimatorConfig.for_robot(so100).offset_prior_sigma_rad == facts.offset_prior_sigma_rad


def test_the_working_range_is_clipped_to_the_urdf(so100):
    data = so100_facts_data()
    data["working_range_rad"]["shoulder_pan"] = [-9.0, 9.0]
    facts = parse_robot_facts(data, so100.model)
    assert (facts.working_lower_rad[0], facts.working_upper_rad[0]) == (so100.model.lower[0], so100.model.upper[0])


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(gripper_joint="jaw"), "gripper_joint 'jaw' is not a joint"),
    (lambda d: d["end_effector"].update(link="hand"), "end_effector.link 'hand' is not a link"),
    (lambda d: d["end_effector"].update(point=[0, 0]), "end_effector.point must be three finite numbers"),
    (lambda d: d["workspace"].update(front=[0.0, -1.0, 0.5]), "horizontal unit vector"),
    (lambda d: d["motors"].pop("gripper"), r"\[motors\] needs one entry per joint; missing gripper"),
    (lambda d: d["motors"].update(gripper=1), "two joints share a motor id"),
    (lambda d: d["offset_prior_sigma_rad"].update(elbow_flex=0), "must be positive"),
    (lambda d: d["working_range_rad"].update(elbow_flex=[1.0, 0.5]), "working_range_rad.elbow_flex"),
    (lambda d: d["working_range_rad"].update(elbow_flex=[5.0, 6.0]), "outside the URDF's limits"),
    (lambda d: d.update(colour="red"), "unknown keys colour"),
    (lambda d: d["lerobot"].pop("gripper"), r"\[lerobot\] needs one entry per joint; missing gripper"),
    (lambda d: d["lerobot"].update(gripper={"sign": 0, "zero_rad": 0.0}), "lerobot.gripper must be"),
    (lambda d: d["lerobot"].update(gripper={"sign": 1, "zero_rad": 4.0}), "within \\+-pi"),
    (lambda d: d["lerobot"].update(gripper={"sign": True, "zero_rad": 0.0}), "lerobot.gripper must be"),
])
def test_mistakes_are_named(so100, edit, message):
    data = so100_facts_data()
    edit(data)
    with pytest.raises(RobotFactsError, match=message):
        parse_robot_facts(data, so100.model, "robot.toml")


def test_lerobot_map_is_optional_and_inverts(so100):
    data = so100_facts_data()
    data.pop("lerobot")
    assert parse_robot_facts(data, so100.model).lerobot_map is None
    lift = so100.facts.lerobot_map["shoulder_lift"]
    pan = so100.facts.lerobot_map["shoulder_pan"]
    assert lift.urdf_rad(0.3) == pytest.approx(0.3 - np.pi / 2) and pan.urdf_rad(0.3) == -0.3
    assert lift.lerobot_rad(lift.urdf_rad(0.3)) == pytest.approx(0.3) and pan.lerobot_rad(-0.3) == 0.3


def test_a_folder_without_robot_toml_is_not_a_robot(so100, tmp_path):
    for name in ("so100.urdf", "exoskeleton.toml"):
        (tmp_path / name).write_text((so100.folder / name).read_text())
    with pytest.raises(UnknownRobotError, match="robot.toml"):
        load_robot(str(tmp_path))
    (tmp_path / "robot.toml").write_text((so100.folder / "robot.toml").read_text())
    assert load_robot(str(tmp_path)).facts.motor_ids == so100.facts.motor_ids

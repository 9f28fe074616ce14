"""fidex.service.control's moves on a fake plant with known faults, on the simulated arm, and the bench's control table."""

import numpy as np
import pytest

from fidex_graph.solve.estimator import FAILED, OK, FrameEstimate
from fidex.service.control import (APPROACH_RAD, HOLD_TOLERANCE_RAD, approach_point, calibrated_goal,
                                   delta_refinement_step, hold, move, observed_joints, reading_goal, resting_sides)

NAMES = ("pan", "lift", "jaw")


class FakePlant:
    """The motor (what the encoder reads, calibrated frame) rests at (1 - sag) * command; link = offset +
    motor, and with `play` (rad) the link trails the motor by up to that much either way, as
    through backlash."""

    def __init__(self, offsets: dict, sag: float = 0.0, play: float = 0.0):
        self.offsets, self.sag, self.play = offsets, sag, play
        self.link = {name: 0.0 for name in offsets}
        self.motor = {name: 0.0 for name in offsets}

    def command(self, targets: dict) -> dict:
        for name, c in targets.items():
            self.motor[name] = (1 - self.sag) * c
            driven = self.offsets[name] + self.motor[name]
            self.link[name] = float(np.clip(self.link[name], driven - self.play, driven + self.play))
        return dict(targets)

    def settle(self) -> None:
        pass

    def reading(self) -> dict:
        return dict(self.motor)


class OvershootPlant(FakePlant):
    """The link carried past the motor by its own momentum: it rests at the side of the play in the
    direction of the last motion, as the simulated pan joint does."""

    def command(self, targets: dict) -> dict:
        for name, c in targets.items():
            self.motor[name] = c
            driven = self.offsets[name] + c
            moved = driven - (self.link[name] - self._side.get(name, 0.0))
            if moved:
                self._side[name] = float(np.sign(moved)) * self.play
            self.link[name] = driven + self._side.get(name, 0.0)
        return dict(targets)

    def __init__(self, offsets: dict, play: float):
        super().__init__(offsets, play=play)
        self._side: dict[str, float] = {}


def _seeing(plant: FakePlant, unobserved=()):
    def estimate(image) -> FrameEstimate:
        return FrameEstimate(OK, [], joints=dict(plant.link), unobserved_joints=list(unobserved))
    return estimate


TARGET = {"pan": 0.4, "lift": -0.8, "jaw": 0.2}
TRUE_OFFSETS = {"pan": 0.05, "lift": -0.07, "jaw": 0.3}
CALIBRATED = {"pan": 0.04, "lift": -0.06, "jaw": 0.0}  # a calibration 0.01 rad off; the jaw not seen
GOAL = reading_goal(TARGET, CALIBRATED)


def test_the_goal_takes_the_offset_and_the_play_on_its_side_and_a_step_corrects_observed_joints_only():
    assert reading_goal(TARGET, {"pan": 0.1}) == pytest.approx({"pan": 0.3, "lift": -0.8, "jaw": 0.2})
    # angle = reading + offset - play * side, so the reading goal adds play * side back
    assert reading_goal(TARGET, {"pan": 0.1}, {"pan": 0.02, "lift": 0.01}, {"pan": -1.0, "lift": 1.0}) == pytest.approx(
        {"pan": 0.28, "lift": -0.79, "jaw": 0.2})
    step = delta_refinement_step({"pan": 1.0, "lift": 2.0, "jaw": 3.0}, TARGET, {"pan": 0.5, "lift": -0.9})
    assert step == pytest.approx({"pan": 0.9, "lift": 2.1, "jaw": 3.0})


def test_observed_joints_leave_out_unobserved_and_failed():
    estimate = FrameEstimate(OK, [], joints={"pan": 0.1, "jaw": 0.2}, unobserved_joints=["jaw"])
    assert observed_joints(estimate) == {"pan": 0.1}
    assert observed_joints(FrameEstimate(FAILED, ["no boards detected"], joints={"pan": 0.1})) == {}


def test_a_joint_held_back_is_not_pushed_further():
    class Blocked(FakePlant):
        def command(self, targets: dict) -> dict:
            taken = super().command(targets)
            self.motor["lift"] = min(self.motor["lift"], -1.0)  # an obstacle stops the lift at -1 rad
            return taken

    plant = Blocked(TRUE_OFFSETS, sag=0.1)
    goal = {"pan": 0.3, "lift": -0.5}
    taken = hold(plant, goal)
    assert taken["lift"] == goal["lift"]  # 0.5 rad short: not chased
    assert abs(plant.motor["pan"] - goal["pan"]) < HOLD_TOLERANCE_RAD  # the other joint's sag still taken out


def test_without_holding_the_readings_errors_shrink_geometrically_under_sag():
    sag = 0.2
    plant = FakePlant(TRUE_OFFSETS, sag=sag)
    result = move(plant, lambda: None, _seeing(plant), TARGET, GOAL, tolerance_rad=1e-9, max_corrections=6, holds=0)
    errors = np.array(result.max_errors_rad)
    assert len(errors) == 7 and not result.converged
    # link = off + (1 - sag) c makes each correction leave `sag` of the error behind.
    np.testing.assert_allclose(errors[1:] / errors[:-1], sag, rtol=1e-6)


def test_holding_the_readings_takes_out_the_sag_without_the_camera():
    plant = FakePlant(TRUE_OFFSETS, sag=0.1)  # up to 0.074 rad short: a loaded servo's ~0.04 rad, and more
    hold(plant, GOAL)
    # the readings reach their goal within a tick (each hold leaves 10 % of the shortfall),
    # so only the calibration's own error is left on the links
    for name in NAMES:
        assert abs(plant.motor[name] - GOAL[name]) < HOLD_TOLERANCE_RAD
        assert plant.link[name] - TARGET[name] == pytest.approx(TRUE_OFFSETS[name] - CALIBRATED[name], abs=2e-3)


def test_converges_through_a_dead_zone():
    plant = FakePlant(TRUE_OFFSETS, play=np.radians(1.0))
    tolerance = np.radians(0.05)
    result = move(plant, lambda: None, _seeing(plant), TARGET, GOAL, tolerance_rad=tolerance, max_corrections=5)
    assert result.converged and result.max_errors_rad[0] > np.radians(1.0)
    assert all(abs(plant.link[n] - TARGET[n]) < tolerance for n in NAMES)


def test_reversing_corrections_swing_across_the_play_unless_every_move_approaches_from_below():
    play = np.radians(1.0)
    straight = OvershootPlant(TRUE_OFFSETS, play)
    result = move(straight, lambda: None, _seeing(straight), TARGET, GOAL, tolerance_rad=np.radians(0.05),
                  max_corrections=6, approach_rad=0.0)
    assert not result.converged
    assert result.max_errors_rad[-1] == pytest.approx(2 * play)  # the limit cycle: +-2 x play, forever
    approached = OvershootPlant(TRUE_OFFSETS, play)
    result = move(approached, lambda: None, _seeing(approached), TARGET, GOAL, tolerance_rad=np.radians(0.05),
                  max_corrections=6)
    assert result.converged and len(result.steps) == 2  # the play's side is one more constant error
    assert all(abs(approached.link[n] - TARGET[n]) < np.radians(0.05) for n in NAMES)


def test_the_approach_starts_below_every_joint():
    assert approach_point({"pan": 0.4, "lift": -0.8}, APPROACH_RAD) == pytest.approx(
        {"pan": 0.4 - APPROACH_RAD, "lift": -0.8 - APPROACH_RAD})
    assert APPROACH_RAD > 2 * np.radians(1.0)  # the simulated play is at most 1 deg either way


def test_unobserved_joints_keep_their_command():
    plant = FakePlant(TRUE_OFFSETS)
    result = move(plant, lambda: None, _seeing(plant, unobserved=("jaw",)), TARGET, GOAL,
                  tolerance_rad=1e-6, max_corrections=3)
    assert result.converged and set(result.steps[-1].errors) == {"pan", "lift"}
    assert result.final_command["jaw"] == TARGET["jaw"]
    assert plant.link["jaw"] == pytest.approx(TARGET["jaw"] + TRUE_OFFSETS["jaw"])


def test_rejects_bad_settings():
    plant = FakePlant(TRUE_OFFSETS)
    with pytest.raises(ValueError):
        move(plant, lambda: None, _seeing(plant), TARGET, GOAL, max_corrections=-1)
    with pytest.raises(ValueError):
        move(plant, lambda: None, _seeing(plant), TARGET, GOAL, tolerance_rad=0.0)
    with pytest.raises(ValueError):
        move(plant, lambda: None, _seeing(plant), TARGET, GOAL, approach_rad=-0.01)
    with pytest.raises(ValueError):
        move(plant, lambda: None, _seeing(plant), TARGET, GOAL, holds=-1)


def test_a_gravity_sided_joint_rests_on_gravity_s_side_and_every_other_on_the_approach_s(so100):
    names = so100.model.joint_names
    lift_out = dict.fromkeys(names, 0.0) | {"shoulder_lift": -0.8}  # the arm leaning out to one side of the lift
    assert set(resting_sides(so100.model, lift_out).values()) == {1.0}  # the motion's sides: every move ends going up
    sides = resting_sides(so100.model, lift_out, ["shoulder_pan", "shoulder_lift"])
    assert sides["shoulder_pan"] == 0.0  # a vertical axis: gravity tells no side, the play's middle
    assert sides["shoulder_lift"] != 0.0 and sides["elbow_flex"] == 1.0
    # leaning the other way turns the torque over, and with it the stop the link rests on
    lift_in = lift_out | {"shoulder_lift": -2.6}
    assert resting_sides(so100.model, lift_in, ["shoulder_lift"])["shoulder_lift"] == -sides["shoulder_lift"]
    play = dict.fromkeys(names, 0.01)
    goal = calibrated_goal(so100.model, lift_out, {}, play, ["shoulder_lift"])
    assert goal["shoulder_lift"] == pytest.approx(-0.8 + 0.01 * sides["shoulder_lift"])
    assert goal["shoulder_pan"] == pytest.approx(0.01) and calibrated_goal(so100.model, lift_out, {}) == lift_out


def test_the_true_calibration_puts_the_loaded_links_on_target_without_the_camera(so100):
    """On the MuJoCo arm (servo compliance, gravity, play on the motor side of the encoders), the
    targets minus the true offsets sag ~2 deg; held at their readings with the play on gravity's
    side, the loaded links land within a tenth of a degree."""
    from fidex.service.sim import sample_world
    from fidex.service.sim.ramped_arm import RampedArm
    from fidex_graph.synthetic.scenes import sample_scene

    names = so100.model.joint_names
    rng = np.random.default_rng(5)
    with sample_world(so100, rng) as world:
        arm = RampedArm(world)
        offsets = world.true_offsets
        play = dict(zip(names, world.faults.backlash_rad.tolist()))  # positive: the encoder on the motor side
        straight, held = [], []
        for _ in range(3):
            target = dict(zip(names, sample_scene(so100, rng).angles.tolist()))
            sides = resting_sides(so100.model, target, names)
            loaded = [i for i, name in enumerate(names) if sides[name] != 0]
            arm.command(reading_goal(target, offsets))
            arm.settle()
            straight += list(np.abs(world.link_angles() - list(target.values()))[loaded])
            hold(arm, calibrated_goal(so100.model, target, offsets, play, names))
            held += list(np.abs(world.link_angles() - list(target.values()))[loaded])
    assert len(held) >= 3
    assert np.median(straight) > np.radians(0.5)
    assert max(held) < np.radians(0.1)


def test_the_bench_control_table_through_a_short_sweep_beats_naive_and_middle_pose(so100):
    from fidex.service.excitation import SweepShape
    from fidex.tools.bench.control import CONTROL_METHODS, control

    rows = {row["method"]: row for row in control(so100, 0, 1, 2, lambda *args: None, SweepShape(1, 2, 0.3))}
    assert tuple(rows) == CONTROL_METHODS
    for row in rows.values():
        assert {"method", "mask_iou", "ee_trans_mm", "ee_rot_deg", "arm_joint_max_deg", "jaw_deg", "frames"} <= set(row)
        assert row["frames"] == 2
    # (the bench's targets, <= 0.5x, are over more worlds: docs/benchmark.md)
    for ours in ("ours_no_delta", "ours_delta"):
        assert rows[ours]["ee_trans_mm"] < min(rows["naive_move"]["ee_trans_mm"], rows["middle_pose"]["ee_trans_mm"])

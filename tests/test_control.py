"""fidex.service.control's delta refinement on a fake plant with known faults, and the bench's control table."""

import numpy as np
import pytest

from fidex_graph.solve.estimator import FAILED, OK, FrameEstimate
from fidex.service.control import (APPROACH_RAD, approach_point, calibrated_command, delta_refinement_step, move,
                             observed_joints)

NAMES = ("pan", "lift", "jaw")


class FakePlant:
    """link = offset + (1 - sag) * motor, the motor turned by the command; with `play` (rad) the link
    trails the motor by up to that much either way, as through backlash."""

    def __init__(self, offsets: dict, sag: float = 0.0, play: float = 0.0):
        self.offsets, self.sag, self.play = offsets, sag, play
        self.link = {name: 0.0 for name in offsets}

    def command(self, targets: dict) -> dict:
        for name, c in targets.items():
            driven = self.offsets[name] + (1 - self.sag) * c
            self.link[name] = float(np.clip(self.link[name], driven - self.play, driven + self.play))
        return dict(targets)

    def settle(self) -> None:
        pass


class OvershootPlant(FakePlant):
    """The link carried past the motor by its own momentum: it rests at the side of the play in the
    direction of the last motion, as the simulated pan joint does."""

    def command(self, targets: dict) -> dict:
        for name, c in targets.items():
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


def test_a_step_corrects_observed_joints_only():
    command = {"pan": 1.0, "lift": 2.0, "jaw": 3.0}
    assert calibrated_command(TARGET, {"pan": 0.1}) == pytest.approx({"pan": 0.3, "lift": -0.8, "jaw": 0.2})
    step = delta_refinement_step(command, TARGET, {"pan": 0.5, "lift": -0.9})
    assert step == pytest.approx({"pan": 0.9, "lift": 2.1, "jaw": 3.0})


def test_observed_joints_leave_out_unobserved_and_failed():
    estimate = FrameEstimate(OK, [], joints={"pan": 0.1, "jaw": 0.2}, unobserved_joints=["jaw"])
    assert observed_joints(estimate) == {"pan": 0.1}
    assert observed_joints(FrameEstimate(FAILED, ["no boards detected"], joints={"pan": 0.1})) == {}


def test_errors_shrink_geometrically_under_sag():
    sag = 0.2
    plant = FakePlant(TRUE_OFFSETS, sag=sag)
    result = move(plant, lambda: None, _seeing(plant), TARGET, CALIBRATED, tolerance_rad=1e-9, max_corrections=6)
    errors = np.array(result.max_errors_rad)
    assert len(errors) == 7 and not result.converged
    # link = off + (1 - sag) c makes each correction leave `sag` of the error behind.
    np.testing.assert_allclose(errors[1:] / errors[:-1], sag, rtol=1e-6)


def test_converges_through_a_dead_zone():
    plant = FakePlant(TRUE_OFFSETS, play=np.radians(1.0))
    tolerance = np.radians(0.05)
    result = move(plant, lambda: None, _seeing(plant), TARGET, CALIBRATED, tolerance_rad=tolerance, max_corrections=5)
    assert result.converged and result.max_errors_rad[0] > np.radians(1.0)
    assert all(abs(plant.link[n] - TARGET[n]) < tolerance for n in NAMES)


def test_reversing_corrections_swing_across_the_play_unless_every_move_approaches_from_below():
    play = np.radians(1.0)
    straight = OvershootPlant(TRUE_OFFSETS, play)
    result = move(straight, lambda: None, _seeing(straight), TARGET, CALIBRATED, tolerance_rad=np.radians(0.05),
                  max_corrections=6, approach_rad=0.0)
    assert not result.converged
    assert result.max_errors_rad[-1] == pytest.approx(2 * play)  # the limit cycle: +-2 x play, forever
    approached = OvershootPlant(TRUE_OFFSETS, play)
    result = move(approached, lambda: None, _seeing(approached), TARGET, CALIBRATED, tolerance_rad=np.radians(0.05),
                  max_corrections=6)
    assert result.converged and len(result.steps) == 2  # the play's side is one more constant error
    assert all(abs(approached.link[n] - TARGET[n]) < np.radians(0.05) for n in NAMES)


def test_the_approach_starts_below_every_joint():
    assert approach_point({"pan": 0.4, "lift": -0.8}, APPROACH_RAD) == pytest.approx(
        {"pan": 0.4 - APPROACH_RAD, "lift": -0.8 - APPROACH_RAD})
    assert APPROACH_RAD > 2 * np.radians(1.0)  # the simulated play is at most 1 deg either way


def test_unobserved_joints_keep_their_command():
    plant = FakePlant(TRUE_OFFSETS)
    result = move(plant, lambda: None, _seeing(plant, unobserved=("jaw",)), TARGET, CALIBRATED,
                  tolerance_rad=1e-6, max_corrections=3)
    assert result.converged and set(result.steps[-1].errors) == {"pan", "lift"}
    assert result.final_command["jaw"] == TARGET["jaw"]
    assert plant.link["jaw"] == pytest.approx(TARGET["jaw"] + TRUE_OFFSETS["jaw"])


def test_rejects_bad_settings():
    plant = FakePlant(TRUE_OFFSETS)
    with pytest.raises(ValueError):
        move(plant, lambda: None, _seeing(plant), TARGET, CALIBRATED, max_corrections=-1)
    with pytest.raises(ValueError):
        move(plant, lambda: None, _seeing(plant), TARGET, CALIBRATED, tolerance_rad=0.0)
    with pytest.raises(ValueError):
        move(plant, lambda: None, _seeing(plant), TARGET, CALIBRATED, approach_rad=-0.01)


def test_delta_refinement_beats_both_open_loop_moves_in_simulation(so100):
    from fidex.tools.bench.control import CONTROL_METHODS, control

    rows = {row["method"]: row for row in control(so100, 0, 1, 1, lambda *args: None)}
    assert tuple(rows) == CONTROL_METHODS
    for row in rows.values():
        assert {"method", "mask_iou", "ee_trans_mm", "ee_rot_deg", "frames"} <= set(row) and row["frames"] == 1
    assert rows["ours_delta"]["ee_trans_mm"] < rows["naive_move"]["ee_trans_mm"]
    assert rows["ours_delta"]["ee_trans_mm"] < rows["ours_no_delta"]["ee_trans_mm"]

"""fidex.service.sweep without processes: the sweep's loop on a plant that records what it is told,
its bounds, its view check and the solve's checkpoints."""

import numpy as np
import pytest

from fidex_graph.synthetic.scenes import sample_scene
from fidex.service.excitation import excitation_stops
from fidex.service.sweep import SweepError, run_sweep, solve_sweep, sweep_bounds, view_keeper


class RecordingArm:
    """Goes exactly where it is told and reads it back; remembers the order of calls."""

    def __init__(self, start):
        self.pose, self.calls = dict(start), []

    def command(self, targets):
        self.pose.update(targets)
        self.calls.append("command")
        return dict(targets)

    def settle(self):
        self.calls.append("settle")

    def reading(self):
        return dict(self.pose)


def test_the_start_and_every_stop_are_settled_in_order_and_only_rests_worth_it_are_looked_at(so100):
    names = so100.model.joint_names
    lower, upper = sweep_bounds(so100)
    start = {n: (lower[n] + upper[n]) / 2 for n in names}
    stops = excitation_stops(start, lower, upper, ["elbow_flex", "wrist_roll"], levels=2)
    arm, looked = RecordingArm(start), []

    def look(count):
        looked.append(dict(arm.pose))
        return [(np.zeros((2, 2, 3), np.uint8), float(len(looked) * 10 + k)) for k in range(count)]

    frames = run_sweep(arm, look, stops, names, frames_per_stop=3)
    assert arm.calls == ["command", "settle"] * len(stops)
    assert looked == [start] + [s.targets for s in stops if s.capture]  # the start at rest first
    assert len(frames) == 3 * len(looked)
    for k, frame in enumerate(frames):  # each frame carries the readings at its rest, in model order
        np.testing.assert_array_equal(frame.readings, [looked[k // 3][n] for n in names])


def test_the_bounds_lie_inside_the_working_range_and_the_limits(so100):
    lower, upper = sweep_bounds(so100)
    for j, name in enumerate(so100.model.joint_names):
        assert max(so100.model.lower[j], so100.facts.working_lower_rad[j]) < lower[name] < upper[name]
        assert upper[name] < min(so100.model.upper[j], so100.facts.working_upper_rad[j])


@pytest.mark.parametrize("seed", range(4))
def test_the_view_check_keeps_the_start_and_refuses_the_arm_turned_away(so100, seed):
    names = so100.model.joint_names
    scene = sample_scene(so100, np.random.default_rng(seed))
    start = dict(zip(names, scene.angles.tolist()))
    keeps_view = view_keeper(so100, scene.camera, scene.base_T_camera, start)
    assert keeps_view(start)
    assert not keeps_view({**start, "shoulder_pan": start["shoulder_pan"] + np.pi})  # its boards face away


def test_checkpoints_must_fit_the_frames(so100):
    with pytest.raises(SweepError, match="do not fit"):
        solve_sweep(so100, sample_scene(so100, np.random.default_rng(0)).camera, [], [1])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_loaded_joints_balance_is_where_gravity_turns_its_side_over_and_the_sweep_straddles_it(so100, seed):
    from fidex_graph.graph.reading_model import gravity_sides
    from fidex.service.excitation import SweepShape
    from fidex.service.sweep import balance_centres, plan_sweep

    names = so100.model.joint_names
    scene = sample_scene(so100, np.random.default_rng(seed))
    start = dict(zip(names, scene.angles.tolist()))
    centres = balance_centres(so100, start)
    assert "shoulder_lift" in centres and "shoulder_pan" not in centres  # the pan's axis is vertical: no load
    for name, centre in centres.items():
        j = names.index(name)
        steps = np.linspace(0.0, 0.5, 26)
        around = np.tile(scene.angles, (2 * len(steps), 1))
        around[:, j] = np.concatenate([centre - steps, centre + steps])
        sides = gravity_sides(so100.model, around)[:, j].reshape(2, -1)
        below, above = (row[np.flatnonzero(row)[0]] for row in sides)  # the nearest known side each way
        assert below * above == -1.0, name  # the load's torque turns over there
    stops = plan_sweep(so100, scene.camera, scene.base_T_camera, start, SweepShape(cycles=1))
    for name, centre in centres.items():
        rests = [s.targets[name] for s in stops if s.joint == name and s.capture]
        straddles = min(rests) < centre < max(rests)
        around_start = plan_sweep(so100, scene.camera, scene.base_T_camera, start, SweepShape(cycles=1), balance=False)
        rests_start = [s.targets[name] for s in around_start if s.joint == name and s.capture]
        # centred on the balance where the view allows it: never straddling less than around the start
        assert straddles or not (min(rests_start) < centre < max(rests_start)), name

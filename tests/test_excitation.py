"""The calibration sweep's trajectory (fidex.service.excitation): every joint over a wide share of
its range, every level reached moving up and moving down, within the bounds, one joint at a time,
the view kept, and a longer sweep extending a shorter one."""

import numpy as np
import pytest

from fidex.service.excitation import APPROACH_RAD, ExcitationError, excitation_stops
from fidex.service.sweep import sweep_bounds


@pytest.fixture
def setting(so100):
    lower, upper = sweep_bounds(so100)
    names = so100.model.joint_names
    start = {n: float(np.clip(0.3 * lower[n] + 0.7 * upper[n], lower[n], upper[n])) for n in names}
    return start, lower, upper, names


def captured(stops, name):
    return [s for s in stops if s.joint == name and s.capture]


def test_each_joint_covers_its_share_of_the_range_at_every_level_both_ways(setting):
    start, lower, upper, names = setting
    stops = excitation_stops(start, lower, upper, names, share=0.6, levels=4)
    for name in names:
        mine = captured(stops, name)
        sides = {}
        for stop in mine:
            sides.setdefault(round(stop.targets[name], 12), set()).add(stop.direction)
        both = sorted(angle for angle, seen in sides.items() if seen == {1, -1})  # rested on from below and above
        assert len(both) == 4, name
        assert both[-1] - both[0] == pytest.approx(0.6 * (upper[name] - lower[name]))


def test_every_target_lies_within_the_bounds_and_each_rest_is_reached_from_its_side(setting):
    start, lower, upper, names = setting
    stops = excitation_stops(start, lower, upper, names, share=1.0, levels=3, cycles=2)
    here = dict(start)
    for stop in stops:
        for name, target in stop.targets.items():
            assert lower[name] <= target <= upper[name], (name, target)
        moved = {n for n in names if stop.targets[n] != here[n]}
        assert moved <= {stop.joint} or stop is stops[0]  # one joint at a time, after the first move home
        step = stop.targets[stop.joint] - here[stop.joint]
        if stop.capture:  # arrived moving its way by more than the play both ways
            assert np.sign(step) == stop.direction and abs(step) >= APPROACH_RAD - 1e-12
        here = stop.targets
    assert here == start  # the sweep ends where it began


def test_a_start_outside_the_bounds_is_brought_inside_first(setting):
    start, lower, upper, names = setting
    outside = {**start, "elbow_flex": upper["elbow_flex"] + 0.2}
    stops = excitation_stops(outside, lower, upper, names)
    assert all(s.targets["elbow_flex"] <= upper["elbow_flex"] for s in stops)


def test_a_longer_sweep_only_adds_stops(setting):
    start, lower, upper, names = setting
    short = excitation_stops(start, lower, upper, names, cycles=1)
    long = excitation_stops(start, lower, upper, names, cycles=3)
    assert long[:len(short)] == short and len(long) == 3 * len(short)


def test_a_joint_whose_stops_would_leave_the_view_sweeps_less(setting):
    start, lower, upper, names = setting
    limit = start["wrist_roll"] + 0.2  # the boards "turn away" above this

    stops = excitation_stops(start, lower, upper, names, share=0.6,
                             keeps_view=lambda pose: pose["wrist_roll"] <= limit)
    assert max(s.targets["wrist_roll"] for s in stops) <= limit
    free = excitation_stops(start, lower, upper, names, share=0.6)
    for name in set(names) - {"wrist_roll"}:  # the other joints are not narrowed
        assert [s.targets[name] for s in stops if s.joint == name] == [s.targets[name] for s in free if s.joint == name]
    frozen = lambda pose: pose["wrist_roll"] == start["wrist_roll"]  # noqa: E731  (any roll loses the view)
    with pytest.raises(ExcitationError, match="wrist_roll: no span"):
        excitation_stops(start, lower, upper, names, keeps_view=frozen)
    skipped = excitation_stops(start, lower, upper, names, keeps_view=frozen, skip_unsweepable=True)
    others = list(dict.fromkeys(s.joint for s in skipped))
    assert others == [n for n in names if n != "wrist_roll"]
    assert skipped == excitation_stops(start, lower, upper, others, keeps_view=frozen)  # the rest sweep as before


@pytest.mark.parametrize("options, message", [
    ({"share": 0.0}, "share"), ({"share": 1.5}, "share"), ({"levels": 1}, "levels"), ({"cycles": 0}, "cycles"),
])
def test_bad_options_are_refused(setting, options, message):
    start, lower, upper, names = setting
    with pytest.raises(ExcitationError, match=message):
        excitation_stops(start, lower, upper, names, **options)


def test_unknown_joints_are_refused(setting):
    start, lower, upper, names = setting
    with pytest.raises(ExcitationError, match="no start or bounds"):
        excitation_stops(start, lower, upper, ["elbow"])


def test_a_span_centres_on_the_angle_asked_for_unless_the_view_refuses_it(setting):
    start, lower, upper, names = setting
    centre = 0.5 * (lower["elbow_flex"] + upper["elbow_flex"]) + 0.3
    stops = excitation_stops(start, lower, upper, names, share=0.4, centres={"elbow_flex": centre})
    levels = [s.targets["elbow_flex"] for s in stops if s.joint == "elbow_flex" and s.capture]
    low, high = min(levels[1:-3]), max(levels[1:-3])  # the levels, not the approach or the way back
    assert (low + high) / 2 == pytest.approx(centre, abs=APPROACH_RAD)
    # a centre whose span the camera refuses falls back to a span around the start
    keeps = lambda pose: abs(pose["elbow_flex"] - start["elbow_flex"]) < 0.5  # noqa: E731
    refused = excitation_stops(start, lower, upper, names, share=0.4, centres={"elbow_flex": start["elbow_flex"] + 1.2},
                               keeps_view=keeps)
    plain = excitation_stops(start, lower, upper, names, share=0.4, keeps_view=keeps)
    assert refused == plain


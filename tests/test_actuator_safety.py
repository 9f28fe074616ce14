"""The safety envelope: hand-worked cases, then properties over adversarial inputs (hypothesis)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fidex.service.actuator.safety import (ARM_MAX_OFFSET_RAD, GRIPPER_MAX_OFFSET_RAD, SafetyConfigError, SafetyLimits,
                                     Watchdog, check_offsets, safe_command)

pytestmark = pytest.mark.integration

JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")


@pytest.fixture(scope="module")
def limits(so100):
    return SafetyLimits.from_robot(so100, max_step_rad=0.1, max_velocity_rad_s=1.0)


def test_limits_come_from_the_urdf(so100, limits):
    assert limits.lower["shoulder_lift"] == -3.55 and limits.upper["shoulder_lift"] == 0.2
    assert limits.lower["elbow_flex"] == -0.174 and limits.upper["gripper"] == 2.0
    assert set(limits.lower) == set(so100.model.joint_names)
    assert limits.max_offset_rad["gripper"] == GRIPPER_MAX_OFFSET_RAD
    assert limits.max_offset_rad["elbow_flex"] == ARM_MAX_OFFSET_RAD
    tighter = SafetyLimits.from_robot(so100, max_offset_rad={"gripper": 0.1})
    assert tighter.max_offset_rad["gripper"] == 0.1 and tighter.max_offset_rad["wrist_flex"] == ARM_MAX_OFFSET_RAD


@pytest.mark.parametrize("change", [
    dict(lower={"a": 1.0}, upper={"a": 0.0}, max_offset_rad={"a": 0.1}),
    dict(lower={"a": 0.0}, upper={"b": 1.0}, max_offset_rad={"a": 0.1}),
    dict(lower={"a": -math.inf}, upper={"a": 1.0}, max_offset_rad={"a": 0.1}),
    dict(lower={}, upper={}, max_offset_rad={}),
    dict(lower={"a": 0.0}, upper={"a": 1.0}, max_offset_rad={"a": -0.1}),
    dict(lower={"a": 0.0}, upper={"a": 1.0}, max_offset_rad={"a": 0.1}, max_step_rad=0.0),
    dict(lower={"a": 0.0}, upper={"a": 1.0}, max_offset_rad={"a": 0.1}, max_velocity_rad_s=math.nan),
    dict(lower={"a": 0.0}, upper={"a": 1.0}, max_offset_rad={"a": 0.1}, command_stale_after_s=0.0),
])
def test_limits_refuse_nonsense(change):
    with pytest.raises(SafetyConfigError):
        SafetyLimits(**change)


def test_a_command_inside_the_envelope_passes_unchanged(limits):
    current = dict.fromkeys(JOINTS, 0.1)
    targets = {"shoulder_pan": 0.15, "elbow_flex": 0.05, "gripper": 0.1}
    command = safe_command(targets, current, limits, dt_s=0.2)
    assert command.sent == targets and command.rejected == []


def test_steps_are_bounded_by_max_step_and_by_velocity(limits):
    current = dict.fromkeys(JOINTS, 0.0)
    assert safe_command({"shoulder_pan": 1.0}, current, limits, dt_s=1.0).sent == {"shoulder_pan": 0.1}
    assert safe_command({"shoulder_pan": -1.0}, current, limits, dt_s=1.0).sent == {"shoulder_pan": -0.1}
    # 1 rad/s for 20 ms allows 0.02 rad, less than max_step_rad
    assert safe_command({"shoulder_pan": 1.0}, current, limits, dt_s=0.02).sent["shoulder_pan"] == pytest.approx(0.02)


def test_targets_are_clamped_to_the_limits(limits):
    current = {"shoulder_lift": 0.15, "elbow_flex": -0.1}
    command = safe_command({"shoulder_lift": 5.0, "elbow_flex": -5.0}, current, limits, dt_s=1.0)
    assert command.sent == {"shoulder_lift": 0.2, "elbow_flex": -0.174}


def test_a_reading_just_outside_the_limits_is_brought_back_inside(limits):
    # 0.05 rad beyond the upper limit, within one step: the nearest safe target is the limit
    command = safe_command({"shoulder_lift": 0.3}, {"shoulder_lift": 0.25}, limits, dt_s=1.0)
    assert command.sent == {"shoulder_lift": 0.2}


def test_a_reading_far_outside_the_limits_refuses_the_command(limits):
    command = safe_command({"shoulder_lift": 0.0}, {"shoulder_lift": 0.5}, limits, dt_s=1.0)
    assert command.sent == {} and "outside" in command.rejected[0]


@pytest.mark.parametrize("bad, words", [
    ({"shoulder_pan": math.nan}, "not a finite number"),
    ({"shoulder_pan": math.inf}, "not a finite number"),
    ({"shoulder_pan": "0.1"}, "not a finite number"),
    ({"shoulder_pan": True}, "not a finite number"),
    ({"shoulder_pan": None}, "not a finite number"),
    ({"shoulder_pan": 10**400}, "not a finite number"),
    ({"Rotation": 0.0}, "unknown joint"),
    ({3: 0.0}, "unknown joint"),
])
def test_one_bad_target_refuses_the_whole_command(limits, bad, words):
    targets = {"elbow_flex": 0.05, **bad}
    command = safe_command(targets, dict.fromkeys(JOINTS, 0.0), limits, dt_s=0.1)
    assert command.sent == {}
    assert len(command.rejected) == 1 and words in command.rejected[0]


def test_missing_or_bad_readings_and_times_refuse(limits):
    assert safe_command({"gripper": 0.0}, {}, limits, 0.1).rejected == ["gripper: no finite reading to move from"]
    assert safe_command({"gripper": 0.0}, {"gripper": math.nan}, limits, 0.1).sent == {}
    for dt in (0.0, -1.0, math.nan, math.inf, None, "0.1"):
        command = safe_command({"gripper": 0.0}, {"gripper": 0.0}, limits, dt)
        assert command.sent == {} and "dt_s" in command.rejected[0]
    assert safe_command(None, {}, limits, 0.1).sent == {}
    assert safe_command({}, {}, limits, 0.1) == safe_command({}, dict.fromkeys(JOINTS, 0.0), limits, 0.1)
    assert safe_command({}, {}, limits, 0.1).sent == {} and safe_command({}, {}, limits, 0.1).rejected == []


def test_numpy_scalars_are_numbers(limits):
    command = safe_command({"gripper": np.float32(0.05)}, {"gripper": np.float64(0.0)}, limits, np.float64(0.5))
    assert command.sent == {"gripper": pytest.approx(0.05)} and isinstance(command.sent["gripper"], float)


# ----------------------------------------------------------------------------- properties

any_float = st.floats(allow_nan=True, allow_infinity=True, width=64)
near_float = st.floats(min_value=-5.0, max_value=5.0)
anything = st.one_of(any_float, near_float, st.integers(min_value=-10**400, max_value=10**400), st.none(),
                     st.booleans(), st.text(max_size=3), st.just(np.float32(np.nan)), st.just(np.float64(1e308)))
joint_or_junk = st.one_of(st.sampled_from(JOINTS), st.text(max_size=8), st.integers(), st.just(math.nan))
motion = st.fixed_dictionaries({"max_step_rad": st.floats(1e-6, 10.0), "max_velocity_rad_s": st.floats(1e-6, 100.0)})


@settings(max_examples=3000, deadline=None)
@given(targets=st.dictionaries(joint_or_junk, anything, max_size=8),
       current=st.dictionaries(st.sampled_from(JOINTS), st.one_of(any_float, near_float), max_size=6),
       dt_s=st.one_of(any_float, st.floats(1e-9, 10.0)), motion=motion)
def test_nothing_outside_the_envelope_is_ever_sent(so100, targets, current, dt_s, motion):
    limits = SafetyLimits.from_robot(so100, **motion)
    command = safe_command(targets, current, limits, dt_s)
    assert not (command.sent and command.rejected)
    assert set(command.sent) <= set(targets) & set(JOINTS)
    for name, value in command.sent.items():
        assert type(value) is float and math.isfinite(value)
        assert limits.lower[name] <= value <= limits.upper[name]
        step = min(limits.max_step_rad, limits.max_velocity_rad_s * dt_s)
        assert abs(value - current[name]) <= step * (1 + 1e-12) + 1e-12


@settings(max_examples=500, deadline=None)
@given(current=st.fixed_dictionaries({name: near_float for name in JOINTS}),
       moves=st.fixed_dictionaries({name: st.floats(-1.0, 1.0) for name in JOINTS}), motion=motion)
def test_reasonable_commands_are_never_refused(so100, current, moves, motion):
    """Readings within the limits and finite targets always give a command: clamped, never refused."""
    limits = SafetyLimits.from_robot(so100, **motion)
    current = {name: min(max(value, limits.lower[name]), limits.upper[name]) for name, value in current.items()}
    targets = {name: current[name] + moves[name] for name in JOINTS}
    command = safe_command(targets, current, limits, dt_s=0.05)
    assert command.rejected == [] and set(command.sent) == set(JOINTS)


# ----------------------------------------------------------------------------- offsets

def test_offsets_are_checked_per_joint(limits):
    check = check_offsets({"elbow_flex": 0.1, "wrist_flex": -0.3, "gripper": 0.8, "jaw": 0.0,
                           "wrist_roll": math.nan}, limits)
    assert check.accepted == {"elbow_flex": 0.1, "gripper": 0.8}
    assert len(check.rejected) == 3
    assert any("wrist_flex" in reason and "exceeds" in reason for reason in check.rejected)
    accepted, rejected = check_offsets({}, limits)
    assert accepted == {} and rejected == []
    assert check_offsets([0.1], limits).accepted == {}


def test_offsets_move_the_limits_into_the_encoders_frame(limits):
    shifted = limits.in_calibrated_frame({"gripper": 0.8, "elbow_flex": -0.1})
    assert shifted.lower["gripper"] == pytest.approx(limits.lower["gripper"] - 0.8)
    assert shifted.upper["elbow_flex"] == pytest.approx(limits.upper["elbow_flex"] + 0.1)
    assert shifted.lower["wrist_flex"] == limits.lower["wrist_flex"]
    assert (shifted.max_step_rad, shifted.max_offset_rad) == (limits.max_step_rad, limits.max_offset_rad)
    assert limits.in_calibrated_frame({}) == limits


@settings(max_examples=1000, deadline=None)
@given(offsets=st.dictionaries(joint_or_junk, anything, max_size=8),
       targets=st.fixed_dictionaries({name: st.floats(-10.0, 10.0) for name in JOINTS}),
       current=st.fixed_dictionaries({name: st.floats(-4.0, 4.0) for name in JOINTS}))
def test_no_true_angle_outside_the_urdf_limits_is_ever_sent(limits, offsets, targets, current):
    accepted = check_offsets(offsets, limits).accepted
    command = safe_command(targets, current, limits.in_calibrated_frame(accepted), dt_s=0.05)
    for name, value in command.sent.items():
        true = value + accepted.get(name, 0.0)
        assert limits.lower[name] - 1e-12 <= true <= limits.upper[name] + 1e-12


@settings(max_examples=1000, deadline=None)
@given(offsets=st.dictionaries(joint_or_junk, anything, max_size=8))
def test_accepted_offsets_are_always_within_bounds(limits, offsets):
    check = check_offsets(offsets, limits)
    for name, value in check.accepted.items():
        assert math.isfinite(value) and abs(value) <= limits.max_offset_rad[name]
    assert len(check.accepted) + len(check.rejected) == len(offsets)


# ----------------------------------------------------------------------------- watchdog

def test_watchdog_holds_until_both_streams_are_fresh():
    dog = Watchdog(command_stale_after_s=0.5, estimate_stale_after_s=1.0)
    assert dog.hold_reasons(0.0) == ["no command received yet", "no estimate received yet"]
    dog.command_received(10.0)
    assert dog.should_hold(10.1)
    dog.estimate_received(10.0)
    assert not dog.should_hold(10.5)
    assert dog.hold_reasons(10.6) == ["last command is 0.600 s old (stale after 0.5 s)"]
    dog.command_received(10.6)
    assert not dog.should_hold(11.0)
    assert dog.should_hold(11.01)  # the estimate went stale
    dog.estimate_received(11.0)
    dog.estimate_received(5.0)  # a late, older estimate does not rewind the watch
    assert not dog.should_hold(11.05)


def test_watchdog_holds_on_a_clock_going_back_or_a_bad_time():
    dog = Watchdog(0.5, 1.0)
    dog.command_received(10.0)
    dog.estimate_received(10.0)
    assert "clock went back" in dog.hold_reasons(9.0)[0]
    assert dog.should_hold(math.nan) and dog.should_hold(None)
    with pytest.raises(ValueError):
        dog.command_received(math.inf)


def test_watchdog_without_an_estimator(limits):
    dog = Watchdog(0.5, math.inf)
    dog.command_received(0.0)
    assert not dog.should_hold(0.4)
    assert Watchdog.from_limits(limits).command_stale_after_s == limits.command_stale_after_s

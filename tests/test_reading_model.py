"""The reading model (fidex_graph.graph.reading_model): sides from the motion history, the reading
factor against central differences and hand-computed cases."""

import gtsam
import numpy as np

from fidex_graph.graph.reading_model import (UNKNOWN, PlaySide, gravity_sides, held_by_gravity, lone_reading_factor,
                                             make_reading_factor, play_sides, reading_residual, unknown_side_sigmas)

STEP = 1e-7


def test_the_side_is_the_last_motions_once_the_play_is_crossed():
    rest, crossing = 0.001, 0.02
    # up past the crossing, a pause with jitter, back down through the play, on down, then up again
    readings = np.array([0.0, 0.01, 0.03, 0.0305, 0.0298, 0.02, 0.015, -0.01, -0.012, 0.0, 0.005, 0.01])
    sides, unknown = play_sides(readings[:, None], rest, crossing)
    np.testing.assert_array_equal(sides[:, 0], [UNKNOWN, UNKNOWN, 1, 1, 1, UNKNOWN, UNKNOWN, -1, -1, UNKNOWN, UNKNOWN, 1])
    np.testing.assert_array_equal(unknown[:, 0], [1, 2, 0, 0, 0, 1, 2, 0, 0, 1, 2, 0])


def test_sides_are_per_joint_and_a_missing_reading_keeps_its_joints():
    side = PlaySide(np.array([0.001, 0.1]), np.array([0.02, 2.0]))  # the second joint in other units
    assert np.array_equal(side.update(np.array([0.0, 0.0])), [UNKNOWN, UNKNOWN])
    assert np.array_equal(side.update(np.array([-0.03, 3.0])), [-1, 1])
    assert np.array_equal(side.update(np.array([np.nan, 3.05])), [-1, 1])
    assert np.array_equal(side.update(np.array([-0.031, 0.5])), [-1, -1])


def test_a_known_side_puts_the_reading_at_its_stop_and_an_unknown_one_at_the_link():
    play, offsets, angles = np.full(4, 0.01), np.full(4, 0.2), np.full(4, 0.5)
    # reading = angle - offset + play * side: sides +1 and -1 exactly at their stops; unknown ones off the link
    readings = angles - offsets + np.array([0.01, -0.01, 0.004, 0.015])
    sides = np.array([1.0, -1.0, UNKNOWN, UNKNOWN])
    residual, _ = reading_residual(angles, offsets, play, readings, sides, np.full(4, 0.002))
    np.testing.assert_allclose(residual, [0.0, 0.0, -0.004 / 0.002, -0.015 / 0.002], atol=1e-9)
    # readings lagging the link (a negative play) sit at the other stops
    both = np.array([1.0, -1.0, 1.0, -1.0])
    lagging, _ = reading_residual(angles, offsets, -play, angles - offsets - play * both, both, np.full(4, 0.002))
    np.testing.assert_allclose(lagging, 0.0, atol=1e-9)


def test_readings_of_unknown_side_in_a_row_count_for_under_two_frames():
    sides = np.array([1.0, UNKNOWN, UNKNOWN])
    sigmas = unknown_side_sigmas(sides, np.array([0, 1, 4]), 0.002, 0.01)
    np.testing.assert_allclose(sigmas, [0.002, np.hypot(0.002, 0.01), 4 * np.hypot(0.002, 0.01)])
    # 1000 frames at one rest: their information sums to under pi^2 / 6 frames' worth, not 1000
    run = np.arange(1, 1001)
    information = np.sum(1 / unknown_side_sigmas(np.full(1000, UNKNOWN), run, 0.0, 1.0) ** 2)
    assert 1.6 < information < np.pi**2 / 6


def test_the_reading_jacobian_matches_central_differences():
    rng = np.random.default_rng(3)
    angles, offsets = rng.normal(size=6), rng.normal(scale=0.05, size=6)
    plays, scales = np.array([0.008, -0.008, 0.008, -0.006, 0.008, -0.008]), np.array([np.pi / 180, -np.pi / 180, 1.0, 0.02, 1.0, 0.5])
    sides = np.array([1.0, -1.0, 1.0, -1.0, UNKNOWN, UNKNOWN])
    excess = np.array([0.001, -0.002, 0.0005, 0.001, 0.004, 0.02])
    readings = (angles - offsets + plays * sides - excess) / scales
    sigma = np.full(6, 0.003)
    _, jacobian = reading_residual(angles, offsets, plays, readings, sides, sigma, scales)
    for variable in range(4):
        for j in range(6):
            args = [angles.copy(), offsets.copy(), plays.copy(), scales.copy()]
            args[variable][j] += STEP
            up = reading_residual(*args[:3], readings, sides, sigma, args[3])[0]
            args[variable][j] -= 2 * STEP
            down = reading_residual(*args[:3], readings, sides, sigma, args[3])[0]
            expected = np.zeros(6)
            expected[j] = jacobian[j, variable]
            np.testing.assert_allclose((up - down) / (2 * STEP), expected, atol=1e-5 * max(1, np.abs(readings).max()))


def test_the_reading_factor_is_huber_robust_per_joint_and_its_jacobian_is_the_residuals():
    keys = [gtsam.symbol(c, j) for c in "qop" for j in range(2)]
    values = gtsam.Values()
    for key, value in zip(keys, [0.3, -0.2, 0.01, 0.0, 0.005, 0.005]):
        values.insert(key, value)
    readings = np.array([0.3 - 0.01 + 0.005, -0.2 - 0.0 + 0.05])  # joint 0 at its +1 stop, joint 1 far off
    sides = np.array([1.0, 1.0])
    factor = make_reading_factor(keys[:2], keys[2:4], keys[4:], readings, sides, np.full(2, 0.002), 2.0)
    residual, derivatives = reading_residual(np.array([0.3, -0.2]), np.array([0.01, 0.0]), np.full(2, 0.005),
                                             readings, sides, np.full(2, 0.002))
    norms = np.abs(residual)
    huber = np.where(norms <= 2.0, norms**2 / 2, 2.0 * norms - 2.0)
    assert np.isclose(factor.error(values), huber.sum())
    plain = make_reading_factor(keys[:2], keys[2:4], keys[4:], readings, sides, np.full(2, 0.002))
    jacobian, _ = plain.linearize(values).jacobian()
    expected = np.hstack([np.diag(derivatives[:, column]) for column in range(3)])
    np.testing.assert_allclose(jacobian, expected)


def test_a_lone_images_reading_factor_is_the_model_without_play():
    values = gtsam.Values()
    q, o = gtsam.symbol("q", 0), gtsam.symbol("o", 0)
    values.insert(q, 0.3)
    values.insert(o, 0.01)
    factor = lone_reading_factor(q, o, 0.25, 0.01)
    residual, derivatives = reading_residual(np.array([0.3]), np.array([0.01]), np.zeros(1), np.array([0.25]),
                                             np.array([UNKNOWN]), np.full(1, 0.01))
    assert np.isclose(factor.error(values), 0.5 * residual[0] ** 2)
    jacobian, _ = factor.linearize(values).jacobian()  # columns in key order: o, q
    np.testing.assert_allclose(jacobian[0], [derivatives[0, 1], derivatives[0, 0]])


def test_gravity_pulls_a_raised_arm_towards_the_side_it_leans_and_leaves_the_vertical_unknown(so100):
    model = so100.model
    lift = model.joint_index("shoulder_lift")
    # shoulder_lift swept through its range, the other joints at zero: the load passes over the joint once
    angles = np.zeros((200, len(model.joints)))
    angles[:, lift] = np.linspace(model.lower[lift] + 0.05, model.upper[lift] - 0.05, 200)
    sides = gravity_sides(model, angles)[:, lift]
    changes = np.flatnonzero(np.diff(sides) != 0)
    # one crossing of the balance, passing through UNKNOWN, and +1 and -1 on either side of it
    assert set(sides[[0, -1]]) == {1.0, -1.0}
    assert UNKNOWN in sides[changes[0]:changes[-1] + 2]
    # shoulder_pan turns about the vertical: gravity never holds it
    assert np.all(gravity_sides(model, angles)[:, model.joint_index("shoulder_pan")] == UNKNOWN)


def test_readings_that_follow_gravity_are_told_from_ones_that_follow_the_motion():
    rng = np.random.default_rng(5)
    frames = 400
    gravity = np.where(np.arange(frames) < 150, 1.0, -1.0)[:, None]  # the load crosses over once
    motion = np.where(np.sin(np.arange(frames) / 9.0) > 0, 1.0, -1.0)[:, None]  # reversals every ~28 frames
    noise = rng.normal(scale=np.radians(0.15), size=(frames, 1))  # vision's angles, not the truth
    offset, play = 0.02, np.radians(0.6)
    assert held_by_gravity(motion, gravity, offset - play * gravity + noise)[0]
    assert not held_by_gravity(motion, gravity, offset - play * motion + noise)[0]
    # gravity on one side throughout: the readings do not jump at reversals, gravity's constant side is
    # taken (offset - play known, the play its prior's) where the motion's would claim a play of 0 known
    assert held_by_gravity(motion, np.ones((frames, 1)), offset - play + noise)[0]
    assert not held_by_gravity(motion, np.ones((frames, 1)), offset - play * motion + noise)[0]
    # where gravity's side is unknown (a vertical axis) the motion's stays whatever the readings do
    assert not held_by_gravity(motion, np.zeros((frames, 1)), offset - play + noise)[0]

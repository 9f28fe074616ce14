"""Levenberg-Marquardt driven from Python (fidex_graph.graph.levenberg_marquardt) against gtsam's own
optimiser on the same graphs: the same solution, never an error above the start."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from fidex_graph.graph import keys, levenberg_marquardt


def pose_graph(rng: np.random.Generator, count: int):
    """A noisy loop of poses (camera keys) with a scalar (a joint key) measured through a Python factor
    against each pose's height: a nonlinear graph of native and Python factors, started far off."""
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    truth = [gtsam.Pose3(gtsam.Rot3.Rz(2 * np.pi * k / count), np.array([np.cos(2 * np.pi * k / count),
                                                                          np.sin(2 * np.pi * k / count), 0.1 * k]))
             for k in range(count)]
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.05)
    graph.add(gtsam.PriorFactorPose3(keys.camera_key(0), truth[0], noise))
    for k in range(count):
        following = (k + 1) % count
        measured = truth[k].between(truth[following]).retract(rng.normal(size=6) * 0.02)
        graph.add(gtsam.BetweenFactorPose3(keys.camera_key(k), keys.camera_key(following), measured, noise))
        values.insert(keys.camera_key(k), truth[k].retract(rng.normal(size=6) * 0.3))
    height = keys.joint_key(0, 0)
    values.insert(height, 0.0)

    def error(this, v, jacobians):
        pose = v.atPose3(this.keys()[0])
        residual = np.array([pose.translation()[2] - 0.1 * v.atDouble(this.keys()[1])])
        if jacobians is not None:
            # right perturbation: the translation moves by R v, the rotation not at first order
            jacobians[0] = np.concatenate([np.zeros(3), pose.rotation().matrix()[2]])[None]
            jacobians[1] = np.array([[-0.1]])
        return residual

    for k in range(1, count):
        graph.add(gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, 0.01), [keys.camera_key(k), height],
                                     lambda this, v, jacobians, k=k: error(this, v, jacobians) - 0.1 * (k - 1)))
    return graph, values


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_python_driven_solve_reaches_gtsams_solution(seed):
    graph, values = pose_graph(np.random.default_rng(seed), 12)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-10)
    params.setAbsoluteErrorTol(1e-12)
    params.setMaxIterations(100)
    ordering = gtsam.Ordering.ColamdNonlinearFactorGraph(graph)
    ours, iterations = levenberg_marquardt.optimise(graph, values, params, ordering)
    theirs = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    assert 1 <= iterations < 100
    assert graph.error(ours) < 1e-3 * graph.error(values)
    assert graph.error(ours) == pytest.approx(graph.error(theirs), rel=1e-6, abs=1e-9)
    for key in values.keys():
        if keys.is_pose(key):
            assert ours.atPose3(key).equals(theirs.atPose3(key), 1e-6)
        else:
            assert ours.atDouble(key) == pytest.approx(theirs.atDouble(key), abs=1e-6)


def test_the_solve_stops_at_its_iteration_limit_and_never_above_its_start():
    graph, values = pose_graph(np.random.default_rng(3), 12)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(1)
    ours, iterations = levenberg_marquardt.optimise(graph, values, params,
                                                    gtsam.Ordering.ColamdNonlinearFactorGraph(graph))
    assert iterations == 1 and graph.error(ours) < graph.error(values)
    # From the solution no step lowers the error: it is returned as it came.
    params.setMaxIterations(50)
    solved, _ = levenberg_marquardt.optimise(graph, values, params, gtsam.Ordering.ColamdNonlinearFactorGraph(graph))
    again, _ = levenberg_marquardt.optimise(graph, solved, params, gtsam.Ordering.ColamdNonlinearFactorGraph(graph))
    assert graph.error(again) <= graph.error(solved)

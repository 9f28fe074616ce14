"""The windowed smoother's reading of its marginals."""

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.graph.temporal_factors import make_state_prior_factor
from fidex_graph.graph.window_smoother import WindowSmoother, joint_covariance


def test_joint_covariance_keeps_the_order_asked_for():
    # Keys asked for out of their sorted order, a pose among scalars: the prior's covariance comes back.
    kept = [keys.joint_key(1, 3), keys.camera_key(0), keys.offset_key(2)]
    values = gtsam.Values()
    values.insert(kept[0], 0.1)
    values.insert(kept[1], gtsam.Pose3())
    values.insert(kept[2], 0.2)
    root = np.random.default_rng(0).normal(size=(8, 8))
    covariance = root @ root.T + np.eye(8)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(make_state_prior_factor(kept, values, covariance))
    isam = gtsam.ISAM2()
    isam.update(graph, values)
    np.testing.assert_allclose(joint_covariance(isam, kept), covariance, atol=1e-9)
    np.testing.assert_allclose(joint_covariance(gtsam.Marginals(graph, values), kept), covariance, atol=1e-9)


def test_moved_beyond_compares_the_newest_and_shared_deltas_with_their_kinds_thresholds():
    # A prior 0.3 rad from the starting value: the first step moves the joint 0.3, which only a
    # threshold under 0.3 calls a move; a past frame's joint (held) is never looked at.
    past, newest, camera = keys.joint_key(0, 0), keys.joint_key(0, 1), keys.camera_key(0)
    window = WindowSmoother({"q": 0.2, "c": (1.0,) * 6})
    noise = gtsam.noiseModel.Isotropic.Sigma(1, 0.01)
    first = gtsam.NonlinearFactorGraph()
    first.add(gtsam.PriorFactorDouble(past, 0.0, noise))
    first.add(gtsam.PriorFactorPose3(camera, gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    values = gtsam.Values()
    values.insert(past, c=0.0)
    values.insert(camera, gtsam.Pose3())
    window.update(first, values, 0.0, (camera,))
    assert not window.moved_beyond()

    second = gtsam.NonlinearFactorGraph()
    second.add(gtsam.PriorFactorDouble(newest, 0.3, noise))
    second.add(gtsam.PriorFactorDouble(past, 0.5, noise))  # moves the held joint by 0.25
    values = gtsam.Values()
    values.insert(newest, c=0.0)
    window.update(second, values, 1.0, (camera,))
    assert window.moved_beyond()  # the newest moved 0.3
    window.iterate()  # the newest relinearised where it moved: no further step needed...
    assert not window.moved_beyond()
    assert window.isam.getDelta().at(past)[0] > 0.2  # ...though the held past joint's delta is still 0.25

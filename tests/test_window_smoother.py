"""The windowed smoother's reading of its marginals."""

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.graph.temporal_factors import make_state_prior_factor
from fidex_graph.graph.window_smoother import joint_covariance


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

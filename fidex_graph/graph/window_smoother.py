"""A windowed smoother on iSAM2 whose elimination follows time, so an update stays local.

gtsam's IncrementalFixedLagSmoother orders every variable in one group (only those about to be
marginalised go first), and with variables shared by every frame (a static camera, the encoder
offsets) COLAMD then builds a Bayes tree whose root holds most of the window: every update
re-eliminates and relinearises everything, and each marginal covariance costs milliseconds
(measured: 4-5x the cost of an update here, docs/tracking.md). Here each variable is grouped by
the frame that made it and the shared variables come last, so the tree is a chain from the
oldest frame to a root holding the newest frame and the shared variables: a new frame touches
only the root, and the marginals the tracker reports every frame are read off the root.

Only the newest frame's variables and the shared ones are relinearised: a past frame's variables
keep the linearisation point they had when they were the newest (their linear delta still
follows the evidence). Relinearising them bought no accuracy on the tracker's recordings but
marked variables all down the chain, and iSAM2 then re-eliminated the whole window
(docs/tracking.md, "Where the time went").

History leaves the window by condensation rather than by iSAM2's marginalizeLeaves, which
breaks when the junction tree has merged two frames into one clique (it climbs to the parent
and leaves the child's keys behind, then segfaults). `condensed` starts a new iSAM2 from the
joint marginal of the variables kept, the newest frame and the shared ones: all that the
causal estimate of the frames to come needs, summarised as one Gaussian prior.
"""

from __future__ import annotations

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.graph.factors import insert_double
from fidex_graph.graph.temporal_factors import make_state_prior_factor


class WindowSmoother:
    """iSAM2 over the frames since it was started or condensed."""

    def __init__(self, thresholds: dict[str, float | tuple[float, ...]]):
        """`thresholds`: how far each kind of variable (keys' letters, fidex_graph.graph.keys; a
        6-tuple for a pose) may move from its linearisation point before it is relinearised."""
        self.thresholds = thresholds
        threshold_map = gtsam.ISAM2ThresholdMap()
        for letter, threshold in thresholds.items():
            threshold_map.insert((letter, np.atleast_1d(np.asarray(threshold, float))))
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(threshold_map)
        params.relinearizeSkip = 1  # look for variables to relinearise at every update
        self.isam = gtsam.ISAM2(params)
        self._made_at: dict[int, float] = {}  # key -> stamp of the update that added it
        self.started_at: float | None = None  # stamp of the first update
        self.result: gtsam.ISAM2Result | None = None
        self._held = gtsam.KeyList()  # the past frames' variables, kept at their linearisation point
        self._free = gtsam.KeyVector()  # the others: the newest frame's and the shared ones
        self._free_limits: np.ndarray | None = None  # their relinearisation thresholds, stacked

    def update(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamp: float,
               shared: tuple[int, ...] = (), remove: list[int] = ()) -> None:
        """Add `factors` and the new `values`, made at `stamp` (s); `shared` are the long-lived
        variables, kept at the root."""
        if self.started_at is None:
            self.started_at = stamp
        new = set(values.keys())
        for key in new:
            self._made_at[key] = stamp
        shared = set(shared)
        groups, top = self._groups(shared)
        self._held, self._free, self._free_limits = gtsam.KeyList(), gtsam.KeyVector(), None
        for key, made in self._made_at.items():
            if made < stamp and key not in shared:
                self._held.push_back(key)
            else:
                self._free.append(key)
        self.result = self.isam.update(factors, values, list(remove), groups, self._held,
                                       self._reeliminated(new, top))

    def iterate(self) -> None:
        """One more Gauss-Newton step: a new frame starts from its prediction, and one step from
        there leaves it short of the minimum (the next step relinearises what moved)."""
        self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], None, self._held)

    def moved_beyond(self) -> bool:
        """Whether a variable the next step may relinearise (the newest and the shared ones) has a
        delta beyond its kind's threshold: else that step would relinearise nothing and only
        repeat the solution."""
        if self._free_limits is None:
            self._free_limits = np.concatenate([np.broadcast_to(self.thresholds[chr(gtsam.Symbol(key).chr())],
                                                                keys.dimension(key)) for key in self._free])
        return bool(np.any(np.abs(self.isam.getDelta().vector(self._free)) > self._free_limits))

    def new_factor_index(self, position: int) -> int:
        """The smoother's index of the factor at `position` in the last update's new factors."""
        return int(self.result.getNewFactorsIndices()[position])

    def estimate(self, key: int):
        """The current estimate of a variable: a gtsam.Pose3 for a camera, else a float."""
        return self.isam.calculateEstimatePose3(key) if keys.is_pose(key) else self.isam.calculateEstimateDouble(key)

    def joint_covariance(self, kept: list[int]) -> np.ndarray:
        """The joint marginal covariance of `kept`, blocks in that order (tangent spaces)."""
        return joint_covariance(self.isam, kept)

    def condensed(self, kept: list[int]) -> "WindowSmoother":
        """A new smoother holding only `kept` (which should be the root's variables: the newest
        frame and the shared ones), with their joint marginal here as its prior."""
        values = gtsam.Values()
        for key in kept:
            if keys.is_pose(key):
                values.insert(key, self.estimate(key))
            else:
                insert_double(values, key, self.estimate(key))
        prior = gtsam.NonlinearFactorGraph()
        prior.add(make_state_prior_factor(kept, values, self.joint_covariance(kept)))
        fresh = WindowSmoother(self.thresholds)
        fresh.update(prior, values, max(self._made_at.values()), ())
        return fresh

    def _groups(self, shared: set[int]) -> tuple[gtsam.KeyGroupMap, int]:
        """Elimination groups: one per stamp in time order, the shared variables last; and that
        last label."""
        stamps = sorted({made for key, made in self._made_at.items() if key not in shared})
        rank = {s: i for i, s in enumerate(stamps)}
        top = len(stamps)
        groups = gtsam.KeyGroupMap()
        for key, made in self._made_at.items():
            groups.insert2(key, top if key in shared else rank[made])
        return groups, top

    def _reeliminated(self, new: set[int], top: int) -> gtsam.KeyList:
        """The newest variables already in the tree, enough of them that with the new ones more
        variables are ordered than there are group labels (ccolamd requires labels below the
        count, and an update orders only what it re-eliminates). In a tree built in time order
        these sit at its top, so re-eliminating them costs little and keeps that order."""
        existing = sorted((key for key in self._made_at if key not in new), key=self._made_at.__getitem__,
                          reverse=True)
        count = min(len(existing), max(0, top + 1 - len(new)))
        keys = gtsam.KeyList()
        for key in existing[:count]:
            keys.push_back(key)
        return keys


def joint_covariance(source, kept: list[int]) -> np.ndarray:
    """The joint marginal covariance of `kept` from an iSAM2 or a gtsam.Marginals, blocks in that
    order (tangent spaces): one matrix from gtsam, not a block per pair of keys through Python."""
    ordered = gtsam.KeyVector()
    for key in kept:
        ordered.append(key)
    return source.jointMarginalCovariance(ordered).fullMatrix()

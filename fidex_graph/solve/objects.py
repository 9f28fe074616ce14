"""Objects located in the robot's base frame from the same image (robots/objects, docs/objects.md).

Each object seen gets one Pose3 variable `base_T_object` (fidex_graph.graph.keys.object_key) and
one corner factor on it, the frame's camera pose and its corner shift, exactly as a link's boards
have (fidex_graph.graph.factors.make_body_corner_factor): the object's corners enter the frame's
graph after the robot's solve, which is then solved again with them, so an object's covariance
carries the camera's uncertainty. The start of each object is the IPPE pose of its best-seen
board through the solved camera; both IPPE solutions are tried against all its boards, and when
they fit about as well (a lone small board seen nearly face-on cannot tell its tilt) the
rotation's sigmas cover both.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from fidex_graph.graph import keys
from fidex_graph.graph.config import EstimatorConfig
from fidex_graph.graph.factors import corner_setup, make_body_corner_factor
from fidex_graph.graph.frame_graph import FrameKeys, MarkerFactor
from fidex_graph.model.objects import ObjectSpec
from fidex_graph.model.transforms import invert
from fidex_graph.solve.policy import wrong_detections, without_markers
from fidex_graph.vision.board_observation import BoardObservation, board_pose_hypotheses

# Two starts whose fits differ by less than this (half a chi2 of 9) leave the object's tilt undecided.
AMBIGUITY_ERROR = 4.5
AMBIGUOUS_REASON = "ambiguous tilt: both of its board's poses fit; the rotation sigmas cover both"


@dataclass
class ObjectEstimate:
    """One object seen in one image."""

    base_T_object: np.ndarray  # 4x4 (m): the object frame (object.toml) in the robot's base frame
    covariance: np.ndarray  # 6x6, base_T_object tangent (rotation rad, then translation m)
    markers: int  # markers its pose rests on
    boards: list[str] = field(default_factory=list)
    rejected_markers: list[int] = field(default_factory=list)
    reasons: list[str] = field(default_factory=list)
    key: int | None = None  # the graph's pose variable it came from: one per static stretch in a track

    @property
    def sigmas(self) -> tuple[np.ndarray, np.ndarray]:
        """(rotation rad (3,), translation m (3,)), 1 sigma in the object frame's tangent."""
        sigmas = np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))
        return sigmas[:3], sigmas[3:]


@dataclass
class ObjectFactor:
    """An object's variable and corner factor in a frame's graph."""

    spec: ObjectSpec
    key: int
    marker: MarkerFactor
    rival_base_T_object: np.ndarray | None  # the other start, when it fit about as well


def add_object_factors(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                       seen: dict[str, tuple[ObjectSpec, list[BoardObservation]]], frame_keys: FrameKeys,
                       camera_matrix: np.ndarray, config: EstimatorConfig) -> list[ObjectFactor]:
    """Each seen object's pose (started from its boards through the camera in `values`) and corner
    factor, added to `graph` and `values`; `seen` maps name -> (spec, its board observations)."""
    added = []
    for index, (name, (spec, observations)) in enumerate(sorted(seen.items())):
        entry = started_object(values, spec, observations, keys.object_key(index), frame_keys, camera_matrix, config)
        graph.add(entry.marker.factor)
        added.append(entry)
    return added


def object_marker_factor(observations: list[BoardObservation], key: int, frame_keys: FrameKeys,
                         camera_matrix: np.ndarray, config: EstimatorConfig) -> MarkerFactor:
    """The corner factor of an object's boards on its pose `key` and the frame's camera (and its
    focal length and corner shift, when the frame has them)."""
    setup = corner_setup(None, observations, sigma_px=config.marker_corner_sigma_px,
                         recovered_sigma_scale=config.recovered_corner_sigma_scale, huber_k=config.huber_k,
                         camera_matrix=camera_matrix, estimate_focal=frame_keys.focal is not None,
                         model_shift=frame_keys.shift is not None)
    factor = make_body_corner_factor(setup, frame_keys.camera, key, frame_keys.focal, frame_keys.shift)
    return MarkerFactor(factor, list(observations), 8)


def started_object(values: gtsam.Values, spec: ObjectSpec, observations: list[BoardObservation], key: int,
                   frame_keys: FrameKeys, camera_matrix: np.ndarray, config: EstimatorConfig) -> ObjectFactor:
    """A new pose variable `key` for the object, inserted into `values` (which hold the frame's
    camera and shift) at the better-fitting of its best board's IPPE poses, with its corner factor
    (not yet added to a graph)."""
    marker = object_marker_factor(observations, key, frame_keys, camera_matrix, config)
    starts = sorted(((marker.chi2(_with(values, key, start)), start) for start in
                     _starts(values.atPose3(frame_keys.camera).matrix(), observations, camera_matrix)),
                    key=lambda pair: pair[0])
    values.insert(key, gtsam.Pose3(starts[0][1]))
    rival = starts[1][1] if len(starts) > 1 and (starts[1][0] - starts[0][0]) / 2 < AMBIGUITY_ERROR else None
    return ObjectFactor(spec, key, marker, rival)


def located_object(base_T_object: np.ndarray, covariance: np.ndarray, observations: list[BoardObservation],
                   rival_base_T_object: np.ndarray | None = None, rejected: list[int] = (),
                   key: int | None = None) -> ObjectEstimate:
    """An object's estimate from its solved pose and 6x6 marginal covariance; with a rival start that
    fit about as well, the rotation's variance grows by the square of half the turn between them."""
    covariance, reasons = np.array(covariance, float), []
    if rival_base_T_object is not None:
        turn = gtsam.Rot3.Logmap(gtsam.Rot3(base_T_object[:3, :3]).between(gtsam.Rot3(rival_base_T_object[:3, :3])))
        covariance[:3, :3] += np.diag((turn / 2) ** 2)
        reasons.append(AMBIGUOUS_REASON)
    return ObjectEstimate(np.array(base_T_object, float), covariance, sum(len(o.marker_ids) for o in observations),
                          [o.board.name for o in observations], list(rejected), reasons, key)


def objects_without_wrong_detections(added: list[ObjectFactor], values: gtsam.Values, config: EstimatorConfig,
                                     seen: dict[str, tuple[ObjectSpec, list[BoardObservation]]]
                                     ) -> tuple[dict[str, tuple[ObjectSpec, list[BoardObservation]]], dict[str, list[int]]]:
    """`seen` without the markers the solution at `values` says were detected wrongly, and those
    markers by object (policy.wrong_detections, as for the robot's boards)."""
    kept, rejected = dict(seen), {}
    for entry in added:
        outliers = wrong_detections(entry.marker, values, config)
        if outliers:
            remaining = without_markers(entry.marker.observations, outliers)
            rejected[entry.spec.name] = sorted(outliers)
            if remaining:
                kept[entry.spec.name] = (entry.spec, remaining)
            else:
                del kept[entry.spec.name]
    return kept, rejected


def _starts(base_T_camera: np.ndarray, observations: list[BoardObservation], camera_matrix: np.ndarray
            ) -> list[np.ndarray]:
    """base_T_object from each IPPE pose of the object's most-seen board."""
    best = max(observations, key=lambda o: len(o.marker_ids))
    object_T_board = best.board.link_T_board  # an object's board sits in the object frame
    return [base_T_camera @ h.camera_T_board @ invert(object_T_board)
            for h in board_pose_hypotheses(best, camera_matrix)]


def _with(values: gtsam.Values, key: int, base_T_object: np.ndarray) -> gtsam.Values:
    trial = gtsam.Values(values)
    trial.insert(key, gtsam.Pose3(base_T_object))
    return trial

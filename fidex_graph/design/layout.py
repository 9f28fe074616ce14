"""Designing an exoskeleton: where on an arm's links to put the boards so every joint is observed.

The steps (1 in fidex_graph.design.settings, 2 in fidex_graph.design.candidates, 3 and 4 in
fidex_graph.design.information, 5 here):

1. Board sizes from the dictionary and the camera: a marker must span `min_marker_px` at the
   farthest working distance, so marker_length = min_marker_px * distance / focal; link boards
   are `link_grid` markers a side, the root's `root_grid` (it also fixes the camera).
2. Candidates: the flat regions of each link's mesh (trimesh's coplanar facets, largest first),
   a board centred on each and lifted along the facet's normal until its square clears the link
   by `standoff_m`; kept when the link comes within `max_gap_m` under most of the square (a
   mount can reach it) and, turned through the joints on either side over their working range,
   neither neighbour link comes within `sweep_clearance_m` of the board. The root also gets
   boards lying on the table beside the base.
3. Views: camera poses and joint angles drawn as the simulated scenes draw them
   (fidex_graph.synthetic.scenes: a sphere of views around the arm's front, over its working ranges).
   A candidate's markers count in a view when the board faces the camera within
   `max_view_angle_deg`, each marker is in the image, spans at least `detect_px` and no link
   mesh hides its centre (ray cast against every link at that pose).
4. Information: per view and candidate, J^T J of the whitened corner residuals at the true state
   (fidex_graph.graph.factors, as fidex_graph.graph.crlb): over camera pose, joints and the corner shift, so
   a layout's information in a view is the sum over its boards, and the Cramér-Rao bound of each
   joint follows from one inverse.
5. Choice: one board per link, by coordinate ascent from each link's most-seen candidate and
   from random layouts, the best end kept:
   maximise the share of views with every joint observable (bound under `observable_deg`), then
   minimise the geometric mean of the joint bounds over all views and joints (the median stops
   moving once most joints are unobserved in most views).

Frames and units as everywhere: metres, radians, 4x4 `parent_T_child`, OpenCV camera frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import trimesh

from fidex_graph.design.candidates import candidates
from fidex_graph.design.information import Figures, Occluders, figures, information, sample_views
from fidex_graph.design.settings import Candidate, DesignError, DesignSettings
from fidex_graph.model.exoskeleton import BoardSpec, ExoskeletonSpec
from fidex_graph.model.robots import Robot

RESTARTS = 12  # random starting layouts of the choice, beside the most-seen one


@dataclass(frozen=True)
class Design:
    spec: ExoskeletonSpec
    chosen: dict[str, Candidate]  # link -> its board's candidate
    figures: Figures
    considered: dict[str, int]  # link -> candidates that passed the checks


def choose(info: np.ndarray, groups: dict[str, list[int]], joints: int, settings: DesignSettings) -> dict[str, int]:
    """One candidate index per link: coordinate ascent on Figures.key from each link's most-seen
    candidate and from RESTARTS random choices (seeded), the best end kept."""
    seen = np.count_nonzero(np.abs(info).sum(axis=(2, 3)) > 0, axis=0)
    rng = np.random.default_rng([settings.seed, 2])
    starts = [{link: max(options, key=lambda k: seen[k]) for link, options in groups.items()}]
    starts += [{link: int(rng.choice(options)) for link, options in groups.items()} for _ in range(RESTARTS)]
    ends = [_ascend(info, groups, joints, settings, start) for start in starts]
    return max(ends, key=lambda end: end[1])[0]


def _ascend(info, groups, joints, settings, chosen: dict[str, int]) -> tuple[dict[str, int], tuple[float, float]]:
    """Change one link's board at a time while that improves the key; the end and its key."""
    best = figures(info, list(chosen.values()), joints, settings).key()
    improved = True
    while improved:
        improved = False
        for link, options in groups.items():
            for k in options:
                trial = {**chosen, link: k}
                key = figures(info, list(trial.values()), joints, settings).key()
                if key > best:
                    best, chosen, improved = key, trial, True
    return chosen, best


def design_layout(robot: Robot, meshes: dict[str, trimesh.Trimesh], settings: DesignSettings = DesignSettings(),
                  progress=lambda stage, done, total: None) -> Design:
    """The layout (see the module docstring). `robot` needs no boards (its spec is ignored)."""
    found = candidates(robot, meshes, settings)
    empty = [link for link, options in found.items() if not options]
    if empty:
        raise DesignError(f"no board fits on {', '.join(empty)} (no flat region that clears its neighbours)")
    progress("candidates", 1, 1)
    options = [c for link in found for c in found[link]]
    groups, start = {}, 0
    for link, listed in found.items():
        groups[link] = list(range(start, start + len(listed)))
        start += len(listed)
    views = sample_views(robot, settings)
    occluders = Occluders(robot, meshes)
    info = np.concatenate([information(robot, views[i:i + 25], options, occluders, settings)
                           for i in _chunks(len(views), 25, progress)])
    chosen = choose(info, groups, len(robot.model.joints), settings)
    spec = layout_spec(robot, {link: options[k] for link, k in chosen.items()}, settings)
    return Design(spec, {link: options[k] for link, k in chosen.items()},
                  figures(info, list(chosen.values()), len(robot.model.joints), settings),
                  {link: len(listed) for link, listed in found.items()})


def _chunks(total: int, size: int, progress):
    for start in range(0, total, size):
        yield start
        progress("views", min(start + size, total), total)


def layout_spec(robot: Robot, chosen: dict[str, Candidate], settings: DesignSettings) -> ExoskeletonSpec:
    """The chosen boards as a spec: named after their links, ids from 0, the root's board first."""
    order = [link for link in robot.model.links if link in chosen]
    needed = sum(chosen[link].grid ** 2 for link in order)
    available = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, settings.dictionary)).bytesList.shape[0]
    if needed > available:
        raise DesignError(f"the boards need {needed} ids; {settings.dictionary} has {available}")
    boards, next_id = [], 0
    for link in order:
        count = chosen[link].grid ** 2
        boards.append(chosen[link].board(_board_name(robot, link), tuple(range(next_id, next_id + count)), settings))
        next_id += count
    return ExoskeletonSpec(settings.dictionary, tuple(boards))


def _board_name(robot: Robot, link: str) -> str:
    """A link's board is named after the link, without a trailing "_link"."""
    return link[:-len("_link")] if link.endswith("_link") else link


def evaluate_spec(robot: Robot, spec: ExoskeletonSpec, meshes: dict[str, trimesh.Trimesh],
                  settings: DesignSettings = DesignSettings()) -> Figures:
    """The same figures for a given layout, on the same views (its boards as they are)."""
    info = information(robot, sample_views(robot, settings), [_FixedCandidate(board) for board in spec.boards],
                       Occluders(robot, meshes), settings)
    return figures(info, list(range(len(spec.boards))), len(robot.model.joints), settings)


@dataclass(frozen=True)
class _FixedCandidate:
    """A board of a given spec standing in for a Candidate."""

    spec_board: BoardSpec

    @property
    def grid(self) -> int:
        return self.spec_board.rows

    def board(self, name: str, ids: tuple[int, ...], settings: DesignSettings) -> BoardSpec:
        return self.spec_board

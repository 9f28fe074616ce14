"""The calibration sweep's trajectory: a pure function of the start pose and the joints' bounds.

What makes the reading model (true = reading + offset - play * side) observable is each joint
seen at rest at several angles, every one of them reached once moving up (side +1) and once
moving down (side -1): the offset is then pinned by the mean of the two sides at a level and
the play by their difference, and levels spread across a wide share of the range keep the
offset apart from what varies with the angle (a board's mount, the camera). So, one joint at a
time, the others held at the start pose where the camera sees the boards:

    level 0 - approach -> level 0 -> level 1 -> ... -> top               (each level reached moving up)
    top + approach     -> top -> ... -> level 0                          (each reached moving down)
    start - approach   -> start                                          (back, moving up)

and the arm looks at every stop at rest, the turning points as well: the batch tells the side
of the play from the readings' history, so the history it sees must hold the turns.

A joint that gravity loads rests on gravity's side of the play whichever way it arrived: only
rests on both sides of its balance (where the load's torque turns over) tell its offset from its
play, so the caller may centre such a joint's span on its balance (`centres`,
fidex.service.sweep.balance_centres).

Angles are in radians in the encoders' calibrated frame, the frame the actuator takes
commands in. A cycle visits every joint once; the stops of `cycles=c` are the first stops of
`cycles=c+1`, so a longer sweep only adds to a shorter one.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

# More than the play both ways (<= 2 x 1 deg) plus the servo's deadband: how far below its target
# every move of fidex.service.control starts; also the least step between two levels here, so each
# level is reached from a known side.
APPROACH_RAD = float(np.radians(3.0))
SHRINK = 0.85  # a span end past which the camera would not see the boards comes this much closer to the centre
MIN_SPAN_SHARE = 0.05  # ...until it is under this share of the range: then the sweep fails for that joint


@dataclass(frozen=True)
class SweepShape:
    """How much of the arm a sweep covers: `fidex calibrate --sweep`'s defaults. Three cycles: where the
    reading model holds they bring offsets and play within 0.05 deg (docs/calibration.md, measured;
    on the MuJoCo arm no length does for the loaded joints, and three cycles err least)."""

    cycles: int = 3  # times over every joint
    levels: int = 3  # rest angles each way per joint
    share: float = 0.6  # of each joint's working range
    frames_per_stop: int = 2  # frames looked at per rest


class ExcitationError(ValueError):
    """No sweep fits the bounds, the levels or the view."""


@dataclass(frozen=True)
class Stop:
    targets: dict[str, float]  # rad, calibrated frame: every joint of the start pose
    joint: str  # the joint this stop moved
    direction: int  # +1: it arrived moving up, -1: moving down (0: it did not move)
    capture: bool  # it arrived from at least APPROACH_RAD away, so the sweep looks at it at rest


def excitation_stops(start: Mapping[str, float], lower: Mapping[str, float], upper: Mapping[str, float],
                     joints: Sequence[str], *, share: float = 0.6, levels: int = 3, cycles: int = 1,
                     keeps_view: Callable[[dict[str, float]], bool] | None = None,
                     centres: Mapping[str, float] | None = None, skip_unsweepable: bool = False) -> list[Stop]:
    """The sweep's stops, joint by joint in the order of `joints`, `cycles` times over.

    `start` (rad), clipped into the bounds, is every joint's pose between phases (the first stop
    brings the arm there); `lower`/`upper` (rad) bound every target of the swept joints, turning
    points included. Each joint's levels span `share` of its range, centred on its start, or on
    its angle in `centres` where one is given and a span around it keeps the view, as far as the
    bounds allow, and its end on the side of any stop `keeps_view` refuses (the caller's test
    that the camera still sees the boards there) pulled toward the centre until none is. A joint
    no span fits raises ExcitationError, or with `skip_unsweepable` is left out of the sweep.
    """
    if not 0 < share <= 1:
        raise ExcitationError(f"share {share!r} must be in (0, 1]")
    if levels < 2 or cycles < 1:
        raise ExcitationError("levels must be >= 2 and cycles >= 1")
    missing = [name for name in joints if name not in start or name not in lower or name not in upper]
    if missing or not joints:
        raise ExcitationError(f"no start or bounds for joints {missing}" if missing else "no joints to sweep")
    if any(lower[name] >= upper[name] for name in joints):
        raise ExcitationError("every lower bound must lie below its upper bound")
    home = {name: float(np.clip(angle, lower[name], upper[name]) if name in joints else angle)
            for name, angle in start.items()}
    spans = {}
    for name in joints:
        try:
            spans[name] = _span(home, name, lower[name], upper[name], share, levels, keeps_view,
                                (centres or {}).get(name))
        except ExcitationError:
            if not skip_unsweepable:
                raise
    stops: list[Stop] = []
    for _ in range(cycles):
        for name, span in spans.items():
            stops += _phase(home, name, np.linspace(*span, levels), lower[name], upper[name])
    return stops


def _span(home: dict[str, float], name: str, lower: float, upper: float, share: float, levels: int,
          keeps_view: Callable[[dict[str, float]], bool] | None, centre: float | None) -> tuple[float, float]:
    """The lowest and highest level of `name` (rad): `share` of the range inside the turning points'
    room, around `centre` if a span there keeps the view, else around the start, narrowed until
    every stop of the phase passes `keeps_view`."""
    if centre is not None:
        try:
            return _span_around(home, name, lower, upper, share, levels, keeps_view, centre)
        except ExcitationError:
            pass
    return _span_around(home, name, lower, upper, share, levels, keeps_view, home[name])


def _span_around(home: dict[str, float], name: str, lower: float, upper: float, share: float, levels: int,
                 keeps_view: Callable[[dict[str, float]], bool] | None, centre: float) -> tuple[float, float]:
    low_bound, high_bound = lower + APPROACH_RAD, upper - APPROACH_RAD
    centre = float(np.clip(centre, low_bound, high_bound))
    width = share * (upper - lower)
    least = max(MIN_SPAN_SHARE * (upper - lower), (levels - 1) * APPROACH_RAD)
    if high_bound - low_bound < least:
        raise ExcitationError(f"{name}: its range {lower:.3f}..{upper:.3f} rad leaves no room to sweep")
    low = float(np.clip(centre - width / 2, low_bound, max(low_bound, high_bound - width)))
    high = min(low + width, high_bound)
    while high - low >= least:
        refused = [] if keeps_view is None else [
            stop.targets[name] for stop in _phase(home, name, np.linspace(low, high, levels), lower, upper)
            if not keeps_view(stop.targets)]
        if not refused:
            return low, high
        # Pull in the end on whose side the camera lost the boards, toward the centre; both ends when
        # that moves neither (the refused stops at or past an end already on the centre).
        was = low, high
        if max(refused) > centre:
            high = centre + SHRINK * (high - centre)
        if min(refused) < centre or max(refused) <= centre:
            low = centre - SHRINK * (centre - low)
        if (low, high) == was:
            low, high = centre - SHRINK * (centre - low), centre + SHRINK * (high - centre)
    raise ExcitationError(f"{name}: no span of {least:.3f} rad or more around {centre:.3f} rad keeps the "
                          "boards in view")


def _phase(home: dict[str, float], name: str, levels: np.ndarray, lower: float, upper: float) -> list[Stop]:
    """One joint up through its levels, down through them, and back to its start, moving up last;
    every target within `lower`..`upper` (rad). Each stop says which way it was reached from the
    one before (the first from the start), and is looked at when that move was longer than
    APPROACH_RAD: the side of the play is then known, turning points included (the batch tells
    the side from the readings it is given, so it must see the turns too)."""
    angles = ([levels[0] - APPROACH_RAD, *levels, levels[-1] + APPROACH_RAD, *levels[::-1]]
              + [home[name] - APPROACH_RAD, home[name]])
    stops, here = [], home[name]
    for angle in np.clip(angles, lower, upper):
        step = float(angle) - here
        stops.append(Stop({**home, name: float(angle)}, name, int(np.sign(step)), abs(step) >= APPROACH_RAD - 1e-9))
        here = float(angle)
    return stops

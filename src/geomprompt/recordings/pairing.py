"""Pairing colour and depth messages by time, streaming.

Each colour frame takes the depth message whose stamp is nearest to its own, if it lies within
``max_dt``; else the frame has no depth (a dropped depth message: ``depth_paired`` false).
Stamps are the header stamps, the receive time where a stamp is 0
(:func:`~geomprompt.recordings.decode.stamp_ns`).

Streaming with a bounded window: colour frames are decided in receive order once ``window``
later colour frames (or the end of the stream) have arrived, so a depth message received up to
``window`` colour frames late still pairs. Stamps need not be monotonic: the nearest stamp is
searched among the buffered depth messages whatever their order, colour frames keep their
receive order (a colour stamp earlier than the previous one is paired as it is and noted once
by the reader), and the depth buffer keeps at most ``4 * window`` messages.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["MAX_DT_LIMIT", "Pairer", "Paired", "check_max_dt", "default_max_dt"]


@dataclass
class Paired:
    """A decided colour frame: its item and stamp, the depth item or ``None``, and ``dt_ns``
    (depth stamp - colour stamp of the nearest depth, paired or not; ``None`` without any)."""

    colour: Any
    stamp: int
    depth: Any | None
    dt_ns: int | None


#: The widest pairing window taken, in seconds: a depth message further than this from its
#: colour frame shows another moment of the scene, whatever the frame rate.
MAX_DT_LIMIT = 1.0


def check_max_dt(max_dt: float) -> float:
    """``max_dt`` (seconds) when in ``(0, MAX_DT_LIMIT]``, else a ``ValueError`` naming
    ``--max-dt``."""
    if not 0 < max_dt <= MAX_DT_LIMIT:
        raise ValueError(
            f"--max-dt {max_dt:g}: expected seconds in (0, {MAX_DT_LIMIT:g}]; a depth message "
            "further from its colour frame shows another moment of the scene (leave --max-dt "
            "out for half the colour period)"
        )
    return max_dt


def default_max_dt(colour_stamps: list[int]) -> float:
    """Half the colour period in seconds, from the median positive gap of ``colour_stamps``
    (ns); 0.05 s when fewer than two distinct stamps are known."""
    gaps = np.diff(np.asarray(sorted(set(colour_stamps)), np.int64))
    return float(np.median(gaps)) / 2e9 if gaps.size else 0.05


class Pairer:
    """Push colour and depth items with their stamps; decided frames come out in order."""

    def __init__(self, max_dt_s: float, window: int = 8) -> None:
        self.max_dt = int(round(max_dt_s * 1e9))
        self.window = window
        self.colours: deque[tuple[int, Any]] = deque()
        self.depths: deque[tuple[int, Any]] = deque(maxlen=4 * window)

    def push_depth(self, stamp: int, item: Any) -> None:
        self.depths.append((stamp, item))

    def push_colour(self, stamp: int, item: Any) -> Iterator[Paired]:
        """Add a colour frame; the frames now decided."""
        self.colours.append((stamp, item))
        while len(self.colours) > self.window:
            yield self._decide(*self.colours.popleft())

    def finish(self) -> Iterator[Paired]:
        """The frames still pending, at the end of the stream."""
        while self.colours:
            yield self._decide(*self.colours.popleft())

    def _decide(self, stamp: int, item: Any) -> Paired:
        if not self.depths:
            return Paired(item, stamp, None, None)
        dts = [d - stamp for d, _ in self.depths]
        k = int(np.argmin(np.abs(dts)))
        dt = dts[k]
        depth = self.depths[k][1] if abs(dt) <= self.max_dt else None
        self._prune(stamp)
        return Paired(item, stamp, depth, dt)

    def _prune(self, stamp: int) -> None:
        """Drop depth older than every pending colour frame could use."""
        oldest = min([stamp, *(s for s, _ in self.colours)]) - self.max_dt
        self.depths = deque((p for p in self.depths if p[0] >= oldest), maxlen=4 * self.window)

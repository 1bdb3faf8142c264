"""Hold the last good depth frame: what a moving camera can do without any model when its depth
sensor fails for a while.

Per frame of a sequence, the depth fed to the frozen segmenter is the frame's own when the
router's health estimator judges it ``usable``, else the last frame of the same sequence judged
so; before any such frame there is nothing to hold and the missing-depth input (zeros) is fed.
The camera moves between frames, so a held map is misaligned with the image by that motion.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["held_depths", "judged_ok"]


def judged_ok(health: Sequence) -> list[bool]:
    """Whether each frame's :class:`~geomprompt.routing.health.DepthHealth` says its depth can
    be used as it is (verdict ``usable``)."""
    return [h.verdict == "usable" for h in health]


def held_depths(
    depths: Sequence[np.ndarray | None], ok: Sequence[bool], sequence: Sequence[int]
) -> list[np.ndarray | None]:
    """The depth each frame is fed when the last good frame is held.

    Args:
        depths: each frame's streamed ``(H,W)`` uint8 depth, ``None`` where none came.
        ok: whether each frame's depth was judged good (:func:`judged_ok`).
        sequence: each frame's sequence number; the frames of a sequence are consecutive and in
            time order, and nothing is held from one sequence into the next.

    Returns:
        Per frame the ``(H,W)`` uint8 depth to feed (the frame's own when ``ok``, else the last
        good one of its sequence), or ``None`` when its sequence had no good frame yet.
    """
    if not len(depths) == len(ok) == len(sequence):
        raise ValueError(f"{len(depths)} depths, {len(ok)} verdicts, {len(sequence)} sequences")
    out: list[np.ndarray | None] = []
    last: np.ndarray | None = None
    for i, (depth, good) in enumerate(zip(depths, ok)):
        if i == 0 or sequence[i] != sequence[i - 1]:
            last = None
        if good and depth is not None:
            last = depth
        out.append(last)
    return out

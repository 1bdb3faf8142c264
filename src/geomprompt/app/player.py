"""The stream player's logic: the mixed-failure stream of ``geomprompt stream-eval``, frame by
frame, with the route auto took on each and the running mIoU of every policy.

Frame ``f`` is test image ``f`` (the split repeated when the stream is longer) under condition
``f`` of :func:`geomprompt.routing.stream.draw_conditions` (clean, missing, or a corruption at a
random severity; runs of mean ``burst``), corrupted as evaluation corrupts that image. Each frame
is one :class:`~geomprompt.app.explorer.Explorer` outcome (so the explorer and the player share
their cache); a policy's running mIoU is that of one confusion matrix summed over the frames
played so far, as ``stream-eval`` scores the whole stream.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from geomprompt.app.explorer import Explorer, Outcome
from geomprompt.app.inputs import Frame, dataset_frame
from geomprompt.app.models import ROUTE_PANELS

__all__ = ["StreamPlayer", "StreamStep"]


@dataclass
class StreamStep:
    """One frame of the stream as the player shows it.

    Attributes:
        index: the frame's place in the stream; ``frame``, ``condition``, ``outcome``: its
            input, its condition and the routes' results.
        routes: the route auto took on every frame so far (``None`` beyond ``index``).
        running_miou: policy (``always-sensor``, ``always-recovery``, ``always-geomprompt``,
            ``auto``) -> mIoU (%) over frames ``0..index``.
    """

    index: int
    frame: Frame
    condition: Any
    outcome: Outcome
    routes: list[str | None]
    running_miou: dict[str, float]


class StreamPlayer:
    """The stream of ``frames`` frames over the explorer's dataset (draws of ``seed``)."""

    def __init__(self, explorer: Explorer, frames: int, seed: int = 0, burst: float = 1.0):
        from geomprompt.routing.stream import draw_conditions

        self.explorer = explorer
        self.conditions = draw_conditions(int(frames), seed, burst)
        self._cms: list[np.ndarray | None] = [None] * len(self.conditions)
        self._routes: list[str | None] = [None] * len(self.conditions)
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.conditions)

    def describe(self, index: int) -> str:
        """Frame ``index``'s condition in words."""
        c = self.conditions[index]
        if c.kind in ("clean", "missing"):
            return f"depth {c.kind}"
        return f"{c.kind} at severity {c.severity:.2f}"

    def _frame(self, index: int) -> Frame:
        dataset = self.explorer.models.dataset
        return dataset_frame(dataset, index % len(dataset))

    def _played(self, index: int) -> Outcome:
        """Frame ``index``'s outcome, its route and confusion matrices recorded."""
        outcome, _ = self.explorer.outcome(self._frame(index), self.conditions[index])
        cms = np.stack([outcome.cms[r] for r in ROUTE_PANELS])  # (4,K,K): 3 routes, auto
        with self._lock:
            self._cms[index], self._routes[index] = cms, outcome.route
        return outcome

    def step(self, index: int) -> StreamStep:
        """Frame ``index`` (clamped to the stream), every earlier frame played first."""
        from geomprompt.routing.policy import miou_of

        index = int(min(max(index, 0), len(self) - 1))
        for earlier in range(index):
            if self._cms[earlier] is None:
                self._played(earlier)
        outcome = self._played(index)
        total = np.sum([self._cms[i] for i in range(index + 1)], axis=0)
        names = [f"always-{r}" for r in ROUTE_PANELS[:3]] + ["auto"]
        running = {n: round(miou_of(total[j]), 2) for j, n in enumerate(names)}
        routes = [self._routes[i] if i <= index else None for i in range(len(self))]
        return StreamStep(
            index, self._frame(index), self.conditions[index], outcome, routes, running
        )

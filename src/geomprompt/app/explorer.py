"""The frame explorer's logic: one frame under one setting -> the four routes' results.

Pure functions of the inputs (no page, no browser): :func:`compute_outcome` corrupts the frame's
depth as evaluation does (:func:`geomprompt.routing.stream.apply_condition`: frame ``i`` draws
from evaluation's generator of image ``i``), runs the ``auto`` pipeline, then each fixed route
it did not choose (the chosen one is the same forward, so its result is reused), and scores
each against the label. :class:`Explorer` keeps the outcomes of the latest settings (an LRU
keyed by frame, corruption and severity) and GeomPrompt's result per frame (it reads no depth,
so no setting changes it).
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geomprompt.app.inputs import Frame
from geomprompt.app.models import ROUTE_PANELS, AppModels

__all__ = ["MISSING", "Explorer", "LRU", "Outcome", "Setting", "compute_outcome"]

#: The corruption choice that removes the depth entirely.
MISSING = "missing"


@dataclass(frozen=True)
class Setting:
    """A corruption (one of :func:`geomprompt.list_corruptions`, or :data:`MISSING`) and its
    severity in ``[0, 1]`` (0: the sensor's depth as it is)."""

    corruption: str
    severity: float

    def condition(self) -> Any:
        """The stream's :class:`~geomprompt.routing.stream.Condition` of this setting."""
        from geomprompt.corruptions import list_corruptions
        from geomprompt.routing.stream import Condition

        if self.corruption == MISSING:
            return Condition("missing", 1.0)
        if self.corruption not in list_corruptions():
            choices = ", ".join([MISSING, *list_corruptions()])
            raise ValueError(f"corruption {self.corruption!r}: choose one of {choices}")
        severity = round(min(1.0, max(0.0, float(self.severity))), 4)
        return Condition("clean") if severity == 0 else Condition(self.corruption, severity)


@dataclass
class Outcome:
    """One frame under one setting.

    Attributes:
        sensor_depth: ``(H,W)`` uint8 as the sensor gave it, or ``None`` (an upload without).
        corrupted: ``(H,W)`` uint8 fed to the routes (all zero when missing).
        labels: route (:data:`~geomprompt.app.models.ROUTE_PANELS`) -> ``(H,W)`` class map.
        prompts: route -> ``(H,W)`` uint8, the depth-like input its segmenter saw (Recovery's
            repaired depth, GeomPrompt's prompt, ...).
        route: the route ``auto`` chose; ``health``: its decision
            (:meth:`~geomprompt.routing.router.RouteDecision.to_dict`).
        miou: route -> the frame's mIoU (%) against its label (``None`` without a label);
            ``cms``: route -> ``(K,K)`` confusion matrix (rows = truth), or ``None``.
        timings_ms: stage -> milliseconds.
        notes: what was repaired or assumed on the way.
    """

    sensor_depth: np.ndarray | None
    corrupted: np.ndarray
    labels: dict[str, np.ndarray]
    prompts: dict[str, np.ndarray]
    route: str
    health: dict[str, Any]
    miou: dict[str, float | None]
    cms: dict[str, np.ndarray | None]
    timings_ms: dict[str, float]
    notes: list[str] = field(default_factory=list)


def corrupted_depth(frame: Frame, condition: Any, seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """``(H,W)`` uint8: the frame's depth under ``condition`` (a
    :class:`~geomprompt.routing.stream.Condition`), and what was assumed."""
    from geomprompt.routing.stream import apply_condition

    if frame.depth is None:
        note = "no depth was given: the frame is treated as missing depth"
        return np.zeros(frame.rgb.shape[:2], np.uint8), [note]
    return apply_condition(frame.depth, condition, frame.index, seed), []


def compute_outcome(
    models: AppModels, frame: Frame, condition: Any, geomprompt: Any = None
) -> tuple[Outcome, Any]:
    """Every route on ``frame`` under ``condition`` (a
    :class:`~geomprompt.routing.stream.Condition`; see the module docstring).

    Args:
        geomprompt: this frame's GeomPrompt :class:`~geomprompt.predict.PipelineResult` when
            already known (it does not depend on the depth), else ``None``.

    Returns:
        ``(outcome, GeomPrompt's result without its logits)``, the second for the next
        setting of this frame.
    """
    t0 = time.perf_counter()
    depth, notes = corrupted_depth(frame, condition, models.seed)
    timings = {"corrupt": (time.perf_counter() - t0) * 1e3}
    with models.lock:
        auto = models.pipes["auto"](frame.rgb, depth)
        results = {"auto": auto, auto.route: auto}
        if geomprompt is not None and "geomprompt" not in results:
            results["geomprompt"] = geomprompt
        for route in ROUTE_PANELS[:3]:
            if route not in results:
                results[route] = models.pipes[route](frame.rgb, depth)
    timings["health"] = auto.timings_ms.get("health", 0.0)
    for route in ROUTE_PANELS[:3]:  # the route auto took ran once, as auto
        r = results[route]
        for stage in ("prompt", "segmenter"):
            if route != "sensor" or stage == "segmenter":
                cached = r is geomprompt  # computed for an earlier setting of this frame
                timings[f"{route}: {stage}"] = 0.0 if cached else r.timings_ms[stage]
    labels = {k: _small(results[k].labels) for k in ROUTE_PANELS}
    cms = {k: _confusion(labels[k], frame.label, len(auto.class_names)) for k in ROUTE_PANELS}
    timings["total"] = (time.perf_counter() - t0) * 1e3
    return Outcome(
        sensor_depth=frame.depth,
        corrupted=depth,
        labels=labels,
        prompts={k: results[k].prompt for k in ROUTE_PANELS},
        route=auto.route,
        health=auto.health,
        miou={k: None if cm is None else _frame_miou(cm) for k, cm in cms.items()},
        cms=cms,
        timings_ms={k: round(v, 1) for k, v in timings.items()},
        notes=[*frame.notes, *notes, *auto.warnings],
    ), _without_logits(results["geomprompt"])


def _without_logits(result: Any) -> Any:
    """``result`` without its ``(K,H,W)`` logits (by far its largest part)."""
    import dataclasses

    import torch

    return dataclasses.replace(result, logits=torch.empty(0))


def _small(labels: np.ndarray) -> np.ndarray:
    """A class map in the smallest integer type that holds it (the cache keeps many)."""
    return labels.astype(np.uint8) if labels.max(initial=0) < 256 else labels.astype(np.int32)


def _confusion(labels: np.ndarray, truth: np.ndarray | None, k: int) -> np.ndarray | None:
    import torch

    from geomprompt.evaluation.metrics import confusion_matrix

    if truth is None:
        return None
    pred = torch.from_numpy(labels.astype(np.int64))
    return confusion_matrix(pred, torch.from_numpy(truth), k).numpy()


def _frame_miou(cm: np.ndarray) -> float:
    from geomprompt.routing.scoring import frame_miou

    return round(frame_miou(cm), 2)


class LRU:
    """A thread-safe least-recently-used cache of at most ``size`` values."""

    def __init__(self, size: int) -> None:
        self.size = int(size)
        self._items: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, key: Any) -> Any:
        """The value under ``key`` (now the most recent), or ``None``."""
        with self._lock:
            if key not in self._items:
                self.misses += 1
                return None
            self.hits += 1
            self._items.move_to_end(key)
            return self._items[key]

    def put(self, key: Any, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)


class Explorer:
    """The app's frames, each setting's :class:`Outcome` computed once (an :class:`LRU` of
    ``cache`` settings) and GeomPrompt's result once per frame."""

    def __init__(self, models: AppModels, cache: int = 64) -> None:
        self.models = models
        self.outcomes = LRU(cache)
        self.geomprompt = LRU(cache)
        self._computing: dict[Any, threading.Lock] = {}
        self._lock = threading.Lock()

    def outcome(self, frame: Frame, setting: Setting | Any) -> tuple[Outcome, bool]:
        """``(outcome, cached)``: the outcome of ``frame`` under ``setting`` (or a stream's
        :class:`~geomprompt.routing.stream.Condition`), and whether it was computed before
        (two requests for one setting compute it once)."""
        condition = setting.condition() if isinstance(setting, Setting) else setting
        key = (frame.key, condition)
        found = self.outcomes.get(key)
        if found is not None:
            return found, True
        with self._key_lock(key):
            found = self.outcomes.get(key)
            if found is not None:
                return found, True
            out, geomprompt = compute_outcome(
                self.models, frame, condition, self.geomprompt.get(frame.key)
            )
            self.geomprompt.put(frame.key, geomprompt)
            self.outcomes.put(key, out)
            return out, False

    def _key_lock(self, key: Any) -> threading.Lock:
        with self._lock:
            if len(self._computing) > 4 * self.outcomes.size:
                self._computing.clear()
            return self._computing.setdefault(key, threading.Lock())

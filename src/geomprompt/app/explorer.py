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

__all__ = ["FIXED_ROUTES", "MISSING", "Explorer", "LRU", "Outcome", "Setting", "compute_outcome"]

#: The corruption choice that removes the depth entirely.
MISSING = "missing"
#: The routes whose pipelines run (auto shows the one it chose).
FIXED_ROUTES = ROUTE_PANELS[:3]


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
        labels: route (:data:`~geomprompt.app.models.ROUTE_PANELS`) -> ``(H,W)`` class map
            (only ``auto`` and the route it chose in a first view: :attr:`complete`).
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

    @property
    def complete(self) -> bool:
        """Every route's segmentation is here (else only the router's choice)."""
        return all(r in self.labels for r in ROUTE_PANELS)


def corrupted_depth(frame: Frame, condition: Any, seed: int = 0) -> tuple[np.ndarray, list[str]]:
    """``(H,W)`` uint8: the frame's depth under ``condition`` (a
    :class:`~geomprompt.routing.stream.Condition`), and what was assumed."""
    from geomprompt.routing.stream import apply_condition

    if frame.depth is None:
        note = "no depth was given: the frame is treated as missing depth"
        return np.zeros(frame.rgb.shape[:2], np.uint8), [note]
    return apply_condition(frame.depth, condition, frame.index, seed), []


def compute_outcome(
    models: AppModels,
    frame: Frame,
    condition: Any,
    known: dict[str, Any] | None = None,
    routes: tuple[str, ...] = FIXED_ROUTES,
) -> tuple[Outcome, dict[str, Any]]:
    """The router's choice and the fixed ``routes`` on ``frame`` under ``condition`` (a
    :class:`~geomprompt.routing.stream.Condition`; see the module docstring).

    The router judges the depth as ``Pipeline(route="auto")`` does
    (:func:`geomprompt.routing.inference.route_frame`); auto's segmentation is then the
    segmentation of the route it chose, the same forward as that route's own pipeline.

    Args:
        known: route -> :class:`~geomprompt.predict.PipelineResult` already computed for this
            frame under this condition (GeomPrompt's under any: it reads no depth).
        routes: the fixed routes computed beside the router's choice: all three for the whole
            outcome, none for the router's choice alone (shown first).

    Returns:
        ``(outcome, route -> result without its logits)``; the outcome holds the routes
        computed and ``auto``.
    """
    from geomprompt.routing.inference import route_frame

    t0 = time.perf_counter()
    depth, notes = corrupted_depth(frame, condition, models.seed)
    timings = {"corrupt": (time.perf_counter() - t0) * 1e3}
    results, computed = dict(known or {}), set()
    with models.lock:
        decision = route_frame(models.pipes["auto"], depth, frame.rgb.shape[:2])
        for route in (decision.route, *routes):
            if route not in results:
                results[route] = _without_logits(models.pipes[route](frame.rgb, depth))
                computed.add(route)
    timings["health"] = decision.health.ms
    for route in (r for r in FIXED_ROUTES if r in results):
        for stage in ("prompt", "segmenter") if route != "sensor" else ("segmenter",):
            ms = results[route].timings_ms[stage] if route in computed else 0.0
            timings[f"{route}: {stage}"] = ms  # 0: computed by an earlier update
    shown = [r for r in FIXED_ROUTES if r in results]
    labels = {r: _small(results[r].labels) for r in shown}
    labels["auto"] = labels[decision.route]
    k = len(models.class_names)
    cms = {r: _confusion(labels[r], frame.label, k) for r in labels}
    timings["total"] = (time.perf_counter() - t0) * 1e3
    warned = [w for r in computed for w in results[r].warnings]
    outcome = Outcome(
        sensor_depth=frame.depth,
        corrupted=depth,
        labels=labels,
        prompts={r: results[r].prompt for r in shown},
        route=decision.route,
        health=decision.to_dict(),
        miou={r: None if cm is None else _frame_miou(cm) for r, cm in cms.items()},
        cms=cms,
        timings_ms={k: round(v, 1) for k, v in timings.items()},
        notes=[*frame.notes, *notes, *dict.fromkeys(warned)],
    )
    return outcome, results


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


def _with_earlier(timings: dict[str, float], earlier: dict[str, float]) -> dict[str, float]:
    """The stages of a whole outcome, those its first view ran (``earlier``) included."""
    if not earlier:
        return timings
    out = {k: timings.get(k) or earlier.get(k, 0.0) for k in {**earlier, **timings}}
    out["total"] = round(timings.get("total", 0.0) + earlier.get("total", 0.0), 1)
    return {k: out[k] for k in [*(k for k in out if k != "total"), "total"]}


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
        self._first = LRU(8)  # the results of first views, for the whole outcome after them
        self._computing: dict[Any, threading.Lock] = {}
        self._lock = threading.Lock()

    def outcome(
        self, frame: Frame, setting: Setting | Any, first: bool = False
    ) -> tuple[Outcome, bool]:
        """``(outcome, cached)``: the outcome of ``frame`` under ``setting`` (or a stream's
        :class:`~geomprompt.routing.stream.Condition`), and whether it was computed before
        (two requests for one setting compute it once).

        Args:
            first: the router's choice alone when the setting is new (the quickest view; the
                whole outcome then reuses it).
        """
        condition = setting.condition() if isinstance(setting, Setting) else setting
        key = (frame.key, condition)
        found = self.outcomes.get(key)
        if found is not None:
            return found, True
        with self._key_lock(key):
            found = self.outcomes.get(key)
            if found is not None:
                return found, True
            earlier, before = self._first.get(key) or ({}, {})
            known = dict(earlier)
            gp = self.geomprompt.get(frame.key)
            if gp is not None:
                known.setdefault("geomprompt", gp)
            routes = () if first else FIXED_ROUTES
            out, results = compute_outcome(self.models, frame, condition, known, routes)
            if "geomprompt" in results:
                self.geomprompt.put(frame.key, results["geomprompt"])
            if out.complete:
                out.timings_ms = _with_earlier(out.timings_ms, before)
                self.outcomes.put(key, out)
            else:
                self._first.put(key, (results, out.timings_ms))
            return out, False

    def _key_lock(self, key: Any) -> threading.Lock:
        with self._lock:
            if len(self._computing) > 4 * self.outcomes.size:
                self._computing.clear()
            return self._computing.setdefault(key, threading.Lock())

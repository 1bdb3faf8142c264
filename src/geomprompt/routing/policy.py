"""From a depth-health estimate to a route: the policy, its fitting and the video hysteresis.

Three routes feed the frozen segmenter ("GeomPrompt", authors' code kja7/geomprompt, MIT):
``sensor`` (the depth as it is), ``recovery`` (GeomPrompt-Recovery repairs it) and ``geomprompt``
(the prompt from RGB alone). The policy has two severity thresholds per health kind: below the
first the sensor depth is used, from the first to the second Recovery, above the second
GeomPrompt (clean depth counts as severity 0, missing as 1). :func:`fit_policy` picks them on a
validation stream to maximise the mIoU of one confusion matrix over the whole stream, and keeps
each route's validation mIoU per kind and severity bin, shown with every choice. A
:class:`FixedPolicy` sends every frame to one route (``always-<route>``): ``fit-router`` keeps
one where it scores at least as well on the validation stream as the fitted thresholds.

:class:`RouteSmoother` is the hysteresis for video: a route toward less use of the sensor
(sensor -> Recovery -> GeomPrompt) is taken after ``to_safer`` consecutive frames asking for it
(at once when the input check found no depth at all), a route back toward the sensor after
``to_riskier`` frames.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geomprompt.constants import PROMPT_FLAGS
from geomprompt.routing.health import KINDS

__all__ = [
    "FIXED_POLICIES",
    "ROUTES",
    "ROUTE_FLAGS",
    "FixedPolicy",
    "RoutePolicy",
    "RouteSmoother",
    "default_policy",
    "fit_policy",
    "miou_of",
]

#: The routes, from most to least use of the sensor depth.
ROUTES: tuple[str, ...] = ("sensor", "recovery", "geomprompt")
#: The flag that provides what each route needs.
ROUTE_FLAGS: dict[str, str] = {
    "sensor": "--depth",
    "recovery": PROMPT_FLAGS["recovery"],
    "geomprompt": PROMPT_FLAGS["geomprompt"],
}
#: The fixed policies, named as in the stream table and ``router.json``'s ``chosen``.
FIXED_POLICIES: tuple[str, ...] = tuple(f"always-{r}" for r in ROUTES)
#: Severity bins of the expected-mIoU table.
BINS: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
#: Threshold candidates (above 1: never).
_GRID: tuple[float, ...] = tuple(np.round(np.arange(0.0, 1.001, 0.05), 2)) + (1.01,)


def miou_of(cm: np.ndarray) -> float:
    """mIoU in percent over all classes (DFormer's convention) of a ``(K,K)`` matrix."""
    cm = np.asarray(cm, np.float64)
    diag = np.diag(cm)
    union = cm.sum(0) + cm.sum(1) - diag
    iou = np.where(union > 0, diag / np.maximum(union, 1), 0.0)
    return 100.0 * float(iou.mean())


def _bin(severity: float) -> int:
    return int(min(len(BINS) - 2, max(0, np.searchsorted(BINS, severity, side="right") - 1)))


def _effective(kind: str, severity: float) -> float:
    return 0.0 if kind == "clean" else 1.0 if kind == "missing" else float(severity)


@dataclass
class RoutePolicy:
    """Per-kind severity thresholds ``(to_recovery, to_geomprompt)`` and the validation mIoU of
    each route per kind and severity bin (``expected[kind][route][bin]``, ``None`` where the
    validation stream had no frame)."""

    thresholds: dict[str, tuple[float, float]]
    expected: dict[str, dict[str, list[float | None]]] = field(default_factory=dict)

    def route(
        self, kind: str, severity: float, available: Sequence[str] = ROUTES
    ) -> tuple[str, dict[str, float | None]]:
        """The route for a health estimate among the ``available`` ones, and each route's
        expected mIoU (validation mIoU of its kind and severity bin)."""
        s = _effective(kind, severity)
        t_rec, t_gp = self.thresholds.get(kind, (0.3, 1.01))
        choice = "sensor" if s < t_rec else "recovery" if s < t_gp else "geomprompt"
        table = self.expected.get(kind, {})
        expected = {r: (table.get(r) or [None] * (len(BINS) - 1))[_bin(s)] for r in ROUTES}
        if choice not in available:
            ranked = sorted(
                available, key=lambda r: -(expected[r] if expected[r] is not None else -1.0)
            )
            order = [r for r in ("recovery", "geomprompt", "sensor") if r in available]
            choice = ranked[0] if expected[ranked[0]] is not None else order[0]
        return choice, expected

    def to_dict(self) -> dict[str, Any]:
        return {
            "thresholds": {k: list(v) for k, v in self.thresholds.items()},
            "bins": list(BINS),
            "expected": self.expected,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RoutePolicy:
        thresholds = {k: (float(v[0]), float(v[1])) for k, v in data["thresholds"].items()}
        return cls(thresholds, data.get("expected", {}))


@dataclass
class FixedPolicy:
    """Every frame on one route, whatever its health.

    Attributes:
        fixed: the route (one of :data:`ROUTES`).
        fitted: the estimator's fitted policy: its expected mIoU is shown with every choice,
            and it picks the route of a frame where ``fixed`` is not among the available ones.
    """

    fixed: str
    fitted: RoutePolicy

    def route(
        self, kind: str, severity: float, available: Sequence[str] = ROUTES
    ) -> tuple[str, dict[str, float | None]]:
        """``fixed`` (else the fitted policy's route among ``available``) and each route's
        expected mIoU."""
        choice, expected = self.fitted.route(kind, severity, available)
        return (self.fixed if self.fixed in available else choice), expected


def default_policy() -> RoutePolicy:
    """The unfitted policy: clean -> sensor, missing -> GeomPrompt, a corruption -> Recovery
    from severity 0.3 on."""
    thresholds = {k: (0.3, 1.01) for k in KINDS}
    thresholds["clean"] = (1.01, 1.01)
    thresholds["missing"] = (0.0, 0.0)
    return RoutePolicy(thresholds)


def _routes_for(
    kinds: np.ndarray, sev: np.ndarray, thresholds: dict[str, tuple[float, float]]
) -> np.ndarray:
    out = np.zeros(len(kinds), np.int64)
    for i, (k, s) in enumerate(zip(kinds, sev)):
        t_rec, t_gp = thresholds[KINDS[k]]
        out[i] = 0 if s < t_rec else 1 if s < t_gp else 2
    return out


def _total(cms: np.ndarray, routes: np.ndarray) -> np.ndarray:
    return cms[np.arange(len(routes)), routes].sum(0)


def fit_policy(
    kinds: np.ndarray, severities: np.ndarray, cms: np.ndarray, rounds: int = 3
) -> RoutePolicy:
    """Thresholds that maximise the stream mIoU, by coordinate ascent over the kinds.

    Args:
        kinds: ``(N,)`` estimated kind index (into :data:`KINDS`) of each validation frame.
        severities: ``(N,)`` estimated severity.
        cms: ``(N,3,K,K)`` each frame's confusion matrix under each route (:data:`ROUTES`).
        rounds: passes over the kinds.
    """
    kinds = np.asarray(kinds)
    sev = np.array([_effective(KINDS[k], s) for k, s in zip(kinds, severities)])
    thresholds = dict(default_policy().thresholds)
    pairs = [(a, b) for a in _GRID for b in _GRID if b >= a]
    best = miou_of(_total(cms, _routes_for(kinds, sev, thresholds)))
    for _ in range(rounds):
        changed = False
        for k, kind in enumerate(KINDS):
            mine = kinds == k
            if not mine.any():
                continue
            rest = _total(cms[~mine], _routes_for(kinds[~mine], sev[~mine], thresholds))
            s_k, c_k = sev[mine], cms[mine]
            # missing depth (effective severity 1) is never sent to the sensor route
            for pair in pairs if kind != "missing" else [p for p in pairs if p[0] <= 1.0]:
                r = np.where(s_k < pair[0], 0, np.where(s_k < pair[1], 1, 2))
                score = miou_of(rest + _total(c_k, r))
                if score > best + 1e-9:
                    best, thresholds[kind], changed = score, pair, True
        if not changed:
            break
    return RoutePolicy(thresholds, expected_table(kinds, sev, cms))


def expected_table(
    kinds: np.ndarray, severities: np.ndarray, cms: np.ndarray
) -> dict[str, dict[str, list[float | None]]]:
    """``{kind: {route: [mIoU of the frames in each severity bin]}}`` from per-frame matrices
    ``(N,3,K,K)``."""
    bins = np.array([_bin(s) for s in severities])
    table: dict[str, dict[str, list[float | None]]] = {}
    for k, kind in enumerate(KINDS):
        mine = kinds == k
        if not mine.any():
            continue
        table[kind] = {}
        for r, route in enumerate(ROUTES):
            row: list[float | None] = []
            for b in range(len(BINS) - 1):
                sel = mine & (bins == b)
                row.append(round(miou_of(cms[sel, r].sum(0)), 2) if sel.any() else None)
            table[kind][route] = row
    return table


_ORDER = {r: i for i, r in enumerate(ROUTES)}


@dataclass
class RouteSmoother:
    """Hysteresis over a sequence of frames (see the module docstring).

    Args:
        to_safer: consecutive frames asking for a route with less sensor use before switching.
        to_riskier: consecutive frames asking for a route with more sensor use before switching.
    """

    to_safer: int = 2
    to_riskier: int = 3
    current: str | None = None
    _pending: str | None = None
    _count: int = 0

    def reset(self) -> None:
        self.current, self._pending, self._count = None, None, 0

    def update(self, route: str, decisive: bool = False) -> str:
        """The route to take this frame, given the one the policy asks for (``decisive``:
        switch at once, e.g. no depth at all)."""
        if self.current is None or decisive or route == self.current:
            self.current = route
            self._pending, self._count = None, 0
            return route
        if route != self._pending:
            self._pending, self._count = route, 0
        self._count += 1
        need = self.to_safer if _ORDER[route] > _ORDER[self.current] else self.to_riskier
        if self._count >= need:
            self.current, self._pending, self._count = route, None, 0
        return self.current

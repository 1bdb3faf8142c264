"""From a depth-health estimate to a route: the policy, its fitting and the video hysteresis.

Three routes feed the frozen segmenter ("GeomPrompt", authors' code kja7/geomprompt, MIT):
``sensor`` (the depth as it is), ``recovery`` (GeomPrompt-Recovery repairs it) and ``geomprompt``
(the prompt from RGB alone). A fitted policy keeps each route's validation mIoU per health kind
and severity bin (``expected``, shown with every choice) and routes a frame to the route whose
expected mIoU is highest there; a route other than the sensor needs to beat the sensor by
:data:`MIN_MARGIN` mIoU and by ``NOISE_Z`` bootstrap standard errors of that difference
(``noise``, measured over the validation images of the bin), else the sensor is used: ties and
differences smaller than their own noise go to the sensor route. Where the validation stream had
no frame of a kind and severity bin, two severity thresholds per kind decide: the sensor depth
up to and including the first, Recovery up to and including the second, GeomPrompt above
(clean depth counts as severity 0, missing as 1). :func:`fit_policy` fits the thresholds on a
validation stream to maximise the mIoU of one confusion matrix over the whole stream. A
:class:`FixedPolicy` sends every frame to one route (``always-<route>``): ``fit-router`` keeps
one where the fitted policy does not beat it by more than its noise.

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
    "MIN_MARGIN",
    "NOISE_Z",
    "ROUTES",
    "ROUTE_FLAGS",
    "FixedPolicy",
    "RouteChoice",
    "RoutePolicy",
    "RouteSmoother",
    "bootstrap_se",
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
#: Severity bins of the expected-mIoU table: ``[0, 0.25)``, ``[0.25, 0.5)``, ``[0.5, 0.75)``,
#: ``[0.75, 1.0]``.
BINS: tuple[float, ...] = (0.0, 0.25, 0.5, 0.75, 1.0)
#: Threshold candidates: a severity at or below the first threshold goes to the sensor, so
#: -0.01 means "never the sensor" (not even at severity 0) and 1.01 "never the next route".
_GRID: tuple[float, ...] = (-0.01,) + tuple(np.round(np.arange(0.0, 1.001, 0.05), 2)) + (1.01,)
#: The least expected-mIoU gain (points) over the sensor route for which a frame leaves it.
MIN_MARGIN = 0.5
#: A fitted decision needs a validation difference of at least this many bootstrap standard
#: errors (:func:`bootstrap_se`); smaller differences keep the simpler choice (the sensor).
NOISE_Z = 2.0
#: Bootstrap resamples of the validation images, and their seed (fixed: fitting is repeatable).
BOOTSTRAP_ROUNDS, BOOTSTRAP_SEED = 200, 0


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


def _by_thresholds(s: np.ndarray | float, t_rec: float, t_gp: float) -> np.ndarray:
    """Route index by the thresholds, edges included: sensor for ``s <= t_rec``, Recovery for
    ``t_rec < s <= t_gp``, GeomPrompt above."""
    s = np.asarray(s, np.float64)
    return np.where(s <= t_rec, 0, np.where(s <= t_gp, 1, 2))


def bootstrap_se(
    cms: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    groups: np.ndarray | None = None,
    rounds: int = BOOTSTRAP_ROUNDS,
) -> float:
    """The standard error of ``mIoU(routes a) - mIoU(routes b)`` over the frames of ``cms``
    ``(N,3,K,K)``, by a paired bootstrap over the validation images.

    Args:
        cms: ``(N,3,K,K)`` each frame's confusion matrix under each route.
        a, b: ``(N,)`` route index per frame of the two policies compared.
        groups: ``(N,)`` the image of each frame (frames of one image are resampled together;
            ``None``: every frame its own image).
        rounds: bootstrap resamples (seeded: the same frames give the same estimate).

    Returns:
        The standard deviation of the difference over the resamples (0 for a single image).
    """
    n = len(cms)
    groups = np.arange(n) if groups is None else np.asarray(groups)
    ids, inverse = np.unique(groups, return_inverse=True)
    if len(ids) < 2:
        return 0.0
    g = len(ids)
    # per image: the summed matrices of its frames, so a resample is a weighted sum
    per_image = np.zeros((2, g, cms.shape[-2] * cms.shape[-1]))
    for j, routes in enumerate((a, b)):
        picked = cms[np.arange(n), np.asarray(routes)].reshape(n, -1).astype(np.float64)
        np.add.at(per_image[j], inverse, picked)
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    draws = rng.integers(0, g, (rounds, g))
    weights = np.stack([np.bincount(d, minlength=g) for d in draws]).astype(np.float64)
    k = cms.shape[-1]
    ma, mb = (_miou_rows((weights @ per_image[j]).reshape(rounds, k, k)) for j in (0, 1))
    return float(np.std(ma - mb))


def _miou_rows(cms: np.ndarray) -> np.ndarray:
    """:func:`miou_of` of each of ``(R,K,K)`` matrices: ``(R,)``."""
    diag = np.diagonal(cms, axis1=1, axis2=2)
    union = cms.sum(1) + cms.sum(2) - diag
    return 100.0 * np.where(union > 0, diag / np.maximum(union, 1), 0.0).mean(1)


@dataclass
class RouteChoice:
    """A policy's route for one health estimate, and why.

    Attributes:
        route: the route taken.
        expected: route -> the validation mIoU of frames like this one (``None``: unknown).
        reason: one line with the numbers behind the choice.
    """

    route: str
    expected: dict[str, float | None]
    reason: str


def _fmt(expected: dict[str, float | None], routes: Sequence[str]) -> str:
    return ", ".join(
        f"{r} {expected[r]:.2f}" if expected[r] is not None else f"{r} unknown" for r in routes
    )


@dataclass
class RoutePolicy:
    """Per-kind severity thresholds ``(to_recovery, to_geomprompt)``, the validation mIoU of
    each route per kind and severity bin (``expected[kind][route][bin]``, ``None`` where the
    validation stream had no frame) and the noise of each route's difference to the sensor there
    (``noise[kind][route][bin]``: bootstrap standard error, mIoU points)."""

    thresholds: dict[str, tuple[float, float]]
    expected: dict[str, dict[str, list[float | None]]] = field(default_factory=dict)
    noise: dict[str, dict[str, list[float | None]]] = field(default_factory=dict)
    noise_z: float = NOISE_Z

    def margin(self, kind: str, route: str, severity: float) -> float:
        """The expected-mIoU gain over the sensor that ``route`` needs at this kind and
        severity: :data:`MIN_MARGIN`, or ``noise_z`` standard errors where that is more."""
        se = (self.noise.get(kind, {}).get(route) or [None] * (len(BINS) - 1))[_bin(severity)]
        return max(MIN_MARGIN, self.noise_z * float(se or 0.0))

    def choose(self, kind: str, severity: float, available: Sequence[str] = ROUTES) -> RouteChoice:
        """The route for a health estimate among the ``available`` ones, each route's expected
        mIoU (validation mIoU of its kind and severity bin) and the reason, with the numbers.

        Where the bin's expected mIoU is known, the route is the one whose expected mIoU is
        highest, unless it beats the sensor route by less than :meth:`margin` (ties included):
        then the sensor. Without a known expected mIoU, the thresholds decide. Depth judged
        missing never goes to the sensor route while another route is available.
        """
        s = _effective(kind, severity)
        table = self.expected.get(kind, {})
        expected = {r: (table.get(r) or [None] * (len(BINS) - 1))[_bin(s)] for r in ROUTES}
        opts = [r for r in ROUTES if r in available] or list(ROUTES)
        if kind == "missing" and len(opts) > 1:  # no depth to send: never the sensor route
            opts = [r for r in opts if r != "sensor"]
        known = {r: expected[r] for r in opts if expected[r] is not None}
        lo, hi = BINS[_bin(s)], BINS[_bin(s) + 1]
        where = f"validation mIoU of {kind} frames at severity {lo:.2f}-{hi:.2f}"
        if len(known) == len(opts):
            best = max(opts, key=lambda r: (known[r], -ROUTES.index(r)))
            shown = f"{where}: {_fmt(expected, opts)}"
            if best != "sensor" and "sensor" in opts:
                gain, need = known[best] - known["sensor"], self.margin(kind, best, s)
                if gain < need:
                    return RouteChoice(
                        "sensor",
                        expected,
                        f"sensor: {best} is ahead by only {gain:.2f} (a route leaves the sensor "
                        f"for a gain of at least {need:.2f}); {shown}",
                    )
                return RouteChoice(
                    best, expected, f"{best}: highest, +{gain:.2f} over the sensor; {shown}"
                )
            return RouteChoice(best, expected, f"{best}: highest; {shown}")
        t_rec, t_gp = self.thresholds.get(kind, (0.3, 1.01))
        choice = ROUTES[int(_by_thresholds(s, t_rec, t_gp))]
        what = "no validation frame like this one" if self.expected else "an unfitted policy"
        why = (
            f"{what} ({kind} at severity {s:.2f}): the thresholds {t_rec:g} / {t_gp:g} give "
            f"{choice}"
        )
        if choice not in opts:
            order = [r for r in ("recovery", "geomprompt", "sensor") if r in opts]
            why += f", not loaded: {order[0]}"
            choice = order[0]
        return RouteChoice(choice, expected, why)

    def route(
        self, kind: str, severity: float, available: Sequence[str] = ROUTES
    ) -> tuple[str, dict[str, float | None]]:
        """``(route, expected mIoU of each route)`` of :meth:`choose`."""
        c = self.choose(kind, severity, available)
        return c.route, c.expected

    def to_dict(self) -> dict[str, Any]:
        return {
            "thresholds": {k: list(v) for k, v in self.thresholds.items()},
            "bins": list(BINS),
            "expected": self.expected,
            "noise": self.noise,
            "noise_z": self.noise_z,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RoutePolicy:
        thresholds = {k: (float(v[0]), float(v[1])) for k, v in data["thresholds"].items()}
        return cls(
            thresholds,
            data.get("expected", {}),
            data.get("noise", {}),
            float(data.get("noise_z", NOISE_Z)),
        )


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
    stream: dict[str, float] = field(default_factory=dict)

    def choose(self, kind: str, severity: float, available: Sequence[str] = ROUTES) -> RouteChoice:
        """``fixed`` (else the fitted policy's choice among ``available``); the expected mIoU
        shown is each fixed policy's validation-stream mIoU (``stream``, the numbers that chose
        it) where known, else the fitted policy's of frames like this one."""
        fitted = self.fitted.choose(kind, severity, available)
        if self.fixed not in available:
            return fitted
        known = {r: self.stream.get(f"always-{r}") for r in ROUTES}
        if all(v is None for v in known.values()):
            return RouteChoice(self.fixed, fitted.expected, f"{self.fixed}: every frame")
        shown = _fmt(known, [r for r in ROUTES if known[r] is not None])
        auto = self.stream.get("auto-fitted")
        tail = f", the fitted policy {auto:.2f}" if auto is not None else ""
        return RouteChoice(
            self.fixed,
            known,
            f"{self.fixed}: every frame (validation stream, always-route mIoU: {shown}{tail})",
        )

    def route(
        self, kind: str, severity: float, available: Sequence[str] = ROUTES
    ) -> tuple[str, dict[str, float | None]]:
        """``(route, expected mIoU of each route)`` of :meth:`choose`."""
        c = self.choose(kind, severity, available)
        return c.route, c.expected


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
        out[i] = int(_by_thresholds(s, *thresholds[KINDS[k]]))
    return out


def _total(cms: np.ndarray, routes: np.ndarray) -> np.ndarray:
    return cms[np.arange(len(routes)), routes].sum(0)


def fit_policy(
    kinds: np.ndarray,
    severities: np.ndarray,
    cms: np.ndarray,
    rounds: int = 3,
    groups: np.ndarray | None = None,
    noise_z: float = NOISE_Z,
) -> RoutePolicy:
    """Thresholds that maximise the stream mIoU, by coordinate ascent over the kinds, and the
    expected-mIoU table with its noise.

    Args:
        kinds: ``(N,)`` estimated kind index (into :data:`KINDS`) of each validation frame.
        severities: ``(N,)`` estimated severity.
        cms: ``(N,3,K,K)`` each frame's confusion matrix under each route (:data:`ROUTES`).
        rounds: passes over the kinds.
        groups: ``(N,)`` the validation image of each frame, for the bootstrap (``None``: each
            frame its own).
        noise_z: standard errors a route must beat the sensor by (:data:`NOISE_Z`).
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
            for pair in pairs if kind != "missing" else [p for p in pairs if p[0] < 1.0]:
                r = _by_thresholds(s_k, *pair)
                score = miou_of(rest + _total(c_k, r))
                if score > best + 1e-9:
                    best, thresholds[kind], changed = score, pair, True
        if not changed:
            break
    table, noise = expected_table(kinds, sev, cms, groups)
    return RoutePolicy(thresholds, table, noise, noise_z)


def expected_table(
    kinds: np.ndarray,
    severities: np.ndarray,
    cms: np.ndarray,
    groups: np.ndarray | None = None,
) -> tuple[dict[str, dict[str, list[float | None]]], dict[str, dict[str, list[float | None]]]]:
    """``({kind: {route: [mIoU of the frames in each severity bin]}}, {kind: {route: [bootstrap
    standard error of route - sensor in that bin]}})`` from per-frame matrices ``(N,3,K,K)``
    (``groups``: the image of each frame, resampled together)."""
    bins = np.array([_bin(s) for s in severities])
    groups = np.arange(len(cms)) if groups is None else np.asarray(groups)
    table: dict[str, dict[str, list[float | None]]] = {}
    noise: dict[str, dict[str, list[float | None]]] = {}
    for k, kind in enumerate(KINDS):
        mine = kinds == k
        if not mine.any():
            continue
        table[kind], noise[kind] = {}, {}
        for r, route in enumerate(ROUTES):
            row: list[float | None] = []
            se: list[float | None] = []
            for b in range(len(BINS) - 1):
                sel = mine & (bins == b)
                row.append(round(miou_of(cms[sel, r].sum(0)), 2) if sel.any() else None)
                if not sel.any():
                    se.append(None)
                    continue
                n = int(sel.sum())
                diff = bootstrap_se(cms[sel], np.full(n, r), np.zeros(n, np.int64), groups[sel])
                se.append(round(diff, 3))
            table[kind][route] = row
            noise[kind][route] = se
    return table, noise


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

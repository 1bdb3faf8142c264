"""The router: health estimate + policy (+ hysteresis for video), saved as one ``router.json``.

``geomprompt fit-router`` writes ``OUT/router.json``; ``predict --route auto --router OUT``,
``eval --depth-source auto --router OUT``, ``stream-eval --router OUT`` and
``Pipeline(..., route="auto", router=...)`` read it with :func:`load_router`. Without a router
file the :meth:`Router.default` rules are used (statistics only, unfitted thresholds).

``router.json``'s ``chosen`` says which policy routes: ``fitted:<estimator>`` (the thresholds
fitted for that health estimator) or a fixed one, ``always-sensor`` / ``always-recovery`` /
``always-geomprompt``. A file without it (written before it existed) uses the fitted policy of
its ``estimator``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.routing.health import DepthHealth, StatsHealth, estimate_health
from geomprompt.routing.policy import (
    FIXED_POLICIES,
    ROUTES,
    FixedPolicy,
    RoutePolicy,
    RouteSmoother,
    default_policy,
)

__all__ = ["ROUTER_FILE", "RouteDecision", "Router", "load_router"]

ROUTER_FILE = "router.json"
_FORMAT = "geomprompt-router"


@dataclass
class RouteDecision:
    """One frame's route, the health behind it and each route's expected mIoU.

    Attributes:
        route: the route taken (after hysteresis).
        health: the :class:`~geomprompt.routing.health.DepthHealth`.
        expected_miou: route -> validation mIoU of frames like this one (``None``: unknown).
        policy_route: what the policy asked for before hysteresis.
        depth_u8: ``(H,W)`` uint8 the sensor / Recovery routes are fed, or ``None``.
        why: the policy's reason, with the expected mIoU behind it (and the hysteresis, when it
            kept another route).
    """

    route: str
    health: DepthHealth
    expected_miou: dict[str, float | None]
    policy_route: str
    depth_u8: np.ndarray | None = None
    why: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "route": self.route,
            "policy_route": self.policy_route,
            "expected_miou": self.expected_miou,
            "why": self.why,
            "health": self.health.to_dict(),
        }


@dataclass
class Router:
    """A health estimator, its fitted policy (or a fixed route) and the video hysteresis.

    Attributes:
        estimators: ``{"stats": StatsHealth, "head": HeadHealth}`` (at least one).
        policies: the fitted :class:`RoutePolicy` of each estimator.
        estimator: the one used (its health estimate and expected mIoU come with every
            decision).
        smoother: hysteresis for sequences (:meth:`decide` with ``sequence=True``).
        info: what it was fitted on (segmenter, data, validation mIoU).
        fixed: ``None`` (the fitted policy of ``estimator`` routes) or the route every frame
            takes (``fit-router`` chose ``always-<fixed>``).
    """

    estimators: dict[str, Any]
    policies: dict[str, RoutePolicy]
    estimator: str = "stats"
    smoother: RouteSmoother = field(default_factory=RouteSmoother)
    info: dict[str, Any] = field(default_factory=dict)
    fixed: str | None = None

    def __post_init__(self) -> None:
        if self.fixed is not None and self.fixed not in ROUTES:
            raise ValueError(f"a fixed route is one of {', '.join(ROUTES)}, not {self.fixed!r}")

    @property
    def chosen(self) -> str:
        """The policy that routes: ``fitted:<estimator>`` or ``always-<route>``."""
        return f"fitted:{self.estimator}" if self.fixed is None else f"always-{self.fixed}"

    @property
    def policy(self) -> RoutePolicy | FixedPolicy:
        """The policy :meth:`decide` follows (the fitted one, or the fixed route)."""
        fitted = self.policies[self.estimator]
        if self.fixed is None:
            return fitted
        val = dict(self.info.get("validation_miou", {}))
        stream = {k: float(v) for k, v in val.items() if k.startswith("always-")}
        if f"auto-{self.estimator}" in val:
            stream["auto-fitted"] = float(val[f"auto-{self.estimator}"])
        return FixedPolicy(self.fixed, fitted, stream)

    @classmethod
    def default(cls) -> Router:
        """Statistics with their default thresholds and the unfitted policy."""
        return cls({"stats": StatsHealth()}, {"stats": default_policy()}, "stats")

    def using(self, estimator: str) -> Router:
        """The same router with another of its estimators (``stats`` or ``head``); a fixed
        route stays chosen."""
        if estimator not in self.estimators:
            raise ValueError(
                f"the router has no {estimator!r} health estimator (it has "
                f"{', '.join(self.estimators)})"
            )
        return Router(
            self.estimators,
            self.policies,
            estimator,
            RouteSmoother(self.smoother.to_safer, self.smoother.to_riskier),
            self.info,
            self.fixed,
        )

    def health(self, depth: Any, hw: tuple[int, int] | None = None):
        """``(DepthHealth, depth_u8 or None)`` of one frame's depth."""
        return estimate_health(depth, self.estimators[self.estimator], hw)

    def decide(
        self,
        depth: Any,
        hw: tuple[int, int] | None = None,
        available: tuple[str, ...] = ROUTES,
        sequence: bool = False,
    ) -> RouteDecision:
        """Judge one frame's depth and pick its route among ``available``.

        Args:
            depth: the raw depth (anything :func:`~geomprompt.routing.health.prepare_depth`
                takes), or ``None``.
            hw: the image's ``(H, W)``.
            available: the routes whose modules are loaded.
            sequence: the frame continues a video: apply the hysteresis.

        A fixed route is taken whenever it is ``available``, even without usable depth (the
        Recovery route then gets what missing depth is, as on the validation stream); depth
        judged missing never goes to the sensor route while another route is available.
        """
        health, u8 = self.health(depth, hw)
        usable = tuple(r for r in available if r == "geomprompt" or u8 is not None)
        if not usable:
            usable = available
        options = available if self.fixed in available else usable
        if health.kind == "missing" and set(options) - {"sensor"}:
            options = tuple(r for r in options if r != "sensor")
        choice = self.policy.choose(health.kind, health.severity, options)
        wanted, route, why = choice.route, choice.route, choice.reason
        if sequence:
            decisive = health.estimator == "input" and health.verdict == "missing"
            route = self.smoother.update(wanted, decisive)
            if route not in usable or route not in options:
                route = wanted
            if route != wanted:
                why = f"{route}: kept by the hysteresis (the policy asks for {why})"
        return RouteDecision(route, health, choice.expected, wanted, u8, why)

    def reset(self) -> None:
        """Forget the hysteresis state (a new video)."""
        self.smoother.reset()

    # ---------------------------------------------------------------------------- files
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": _FORMAT,
            "version": 1,
            "estimator": self.estimator,
            "chosen": self.chosen,
            "estimators": {k: v.to_dict() for k, v in self.estimators.items()},
            "policies": {k: v.to_dict() for k, v in self.policies.items()},
            "smoothing": {
                "to_safer": self.smoother.to_safer,
                "to_riskier": self.smoother.to_riskier,
            },
            "info": self.info,
        }

    def save(self, folder: str | os.PathLike) -> Path:
        """Write ``folder/router.json`` atomically; returns its path."""
        from geomprompt.utils import write_json

        return write_json(Path(folder) / ROUTER_FILE, self.to_dict())

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "router") -> Router:
        from geomprompt.routing.head import HeadHealth

        if data.get("format") != _FORMAT:
            raise ValueError(f"{where} is not a router file (written by `geomprompt fit-router`)")
        estimators: dict[str, Any] = {}
        for name, spec in data["estimators"].items():
            if spec.get("type") == "head":
                estimators[name] = HeadHealth.from_dict(spec, where)
            else:
                estimators[name] = StatsHealth(dict(spec["thresholds"]))
        policies = {k: RoutePolicy.from_dict(v) for k, v in data["policies"].items()}
        smooth = data.get("smoothing", {})
        smoother = RouteSmoother(int(smooth.get("to_safer", 2)), int(smooth.get("to_riskier", 3)))
        estimator = data.get("estimator", "stats")
        for name, where_from in ((estimator, estimators), (estimator, policies)):
            if name not in where_from:
                kind = "health estimator" if where_from is estimators else "fitted policy"
                raise ValueError(
                    f"{where} uses the estimator {name!r}, but holds no {kind} of that name (it "
                    f"has {', '.join(where_from) or 'none'}); fit it again with "
                    "`geomprompt fit-router`"
                )
        fixed = _fixed_of(data.get("chosen", f"fitted:{estimator}"), estimator, where)
        return cls(estimators, policies, estimator, smoother, data.get("info", {}), fixed)


def _fixed_of(chosen: Any, estimator: str, where: str) -> str | None:
    """The fixed route ``router.json``'s ``chosen`` names (``None``: the fitted policy)."""
    if chosen == f"fitted:{estimator}":
        return None
    if chosen in FIXED_POLICIES:
        return str(chosen)[len("always-") :]
    raise ValueError(
        f"{where}: 'chosen' is {chosen!r}, expected 'fitted:{estimator}' (its estimator) or one "
        f"of {', '.join(FIXED_POLICIES)}; fit it again with `geomprompt fit-router`"
    )


def load_router(path: str | os.PathLike | Router | None) -> Router:
    """A router from ``router.json`` or the folder holding it (``None``: :meth:`Router.default`)."""
    if path is None:
        return Router.default()
    if isinstance(path, Router):
        return path
    p = Path(path)
    file = p / ROUTER_FILE if p.is_dir() else p
    if not file.is_file():
        raise FileNotFoundError(
            f"--router {p}: no {ROUTER_FILE} there; pass the folder written by "
            "`geomprompt fit-router --out FOLDER` (or its router.json)"
        )
    try:
        data = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--router {file} is not valid JSON: {err}") from None
    try:
        return Router.from_dict(data, f"--router {file}")
    except (KeyError, TypeError, IndexError) as err:
        raise ValueError(
            f"--router {file} is damaged ({type(err).__name__}: {err}); fit it again with "
            "`geomprompt fit-router`"
        ) from None

"""Depth-failure-aware inference: judge each frame's depth, route it to the frozen segmenter's
sensor input, GeomPrompt-Recovery or GeomPrompt (docs/routing.md).

* :mod:`~geomprompt.routing.features`, :mod:`~.health`, :mod:`~.head`: the per-frame health
  estimate (statistics, and a small head trained on the corruption suite's free labels);
* :mod:`~.policy`, :mod:`~.router`: thresholds from health to route, hysteresis, ``router.json``;
* :mod:`~.inference`: the forward of each route (:func:`~.inference.route_logits`), shared by
  ``Pipeline(route=...)``, the evaluation's ``--depth-source auto`` and the stream;
  :mod:`~.overlay`: predict's route banner and the route colours;
* :mod:`~.stream`, :mod:`~.scoring`: the mixed-failure stream's conditions and its scores.

This package imports nothing of the evaluation. The commands that fit and measure a router on a
dataset (``fit-router``, ``stream-eval``), their configs and drivers are
:mod:`geomprompt.evaluation.routed` (with the health check's cost next to GeomPrompt's,
:mod:`~geomprompt.evaluation.routed.latency`); the stream figure is
:mod:`geomprompt.reports.stream_figure`.

Names are imported lazily so that ``geomprompt --help`` does not import torch.
"""

from geomprompt.lazy import lazy_attributes

__all__ = [
    "ROUTES",
    "DepthHealth",
    "RouteDecision",
    "RoutePolicy",
    "RouteSmoother",
    "Router",
    "estimate_health",
    "load_router",
    "route_logits",
]

_WHERE = {
    "ROUTES": "policy",
    "RoutePolicy": "policy",
    "RouteSmoother": "policy",
    "DepthHealth": "health",
    "estimate_health": "health",
    "RouteDecision": "router",
    "Router": "router",
    "load_router": "router",
    "route_logits": "inference",
}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)

"""Depth-failure-aware inference: judge each frame's depth, route it to the frozen segmenter's
sensor input, GeomPrompt-Recovery or GeomPrompt (docs/routing.md).

* :mod:`~geomprompt.routing.features`, :mod:`~.health`, :mod:`~.head`: the per-frame health
  estimate (statistics, and a small head trained on the corruption suite's free labels);
* :mod:`~.policy`, :mod:`~.router`: thresholds from health to route, hysteresis, ``router.json``;
* :mod:`~.inference`, :mod:`~.overlay`: ``Pipeline(route=...)`` and predict's route banner;
* :mod:`~.stream`, :mod:`~.scoring`: the mixed-failure stream's conditions and its scores;
* :mod:`~.config`: the configs of ``fit-router`` and ``stream-eval``, whose runs on a dataset
  live with the other measurements in :mod:`geomprompt.evaluation` (``routed``,
  ``router_fit``, ``stream_eval``, ``routing_cli``), so that this package imports nothing of
  the evaluation and the evaluation's ``--depth-source auto`` can import it;
* :mod:`~.bench`: the health check's cost next to GeomPrompt's; :mod:`~.figure`: the stream
  figure; :mod:`~.video`: a video with a depth dropout burst and predict's switch latency;
  :mod:`~.demo`: pieces of the demo's routing step.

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
    "health_latency",
    "load_router",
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
    "health_latency": "bench",
}

__getattr__, __dir__ = lazy_attributes(__name__, _WHERE, __all__)

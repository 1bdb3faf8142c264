"""Moved to :mod:`geomprompt.evaluation.routed.config`."""

from geomprompt.evaluation.routed.config import FitRouterConfig, RoutingOptions, StreamEvalConfig

__all__ = ["FitRouterConfig", "RoutingOptions", "StreamEvalConfig"]

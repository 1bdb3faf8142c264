"""Moved to :mod:`geomprompt.evaluation.routed.latency`."""

from geomprompt.evaluation.routed.latency import health_latency, test_depth

__all__ = ["health_latency", "test_depth"]

"""Moved to :mod:`geomprompt.evaluation.routed.stream_eval`."""

from geomprompt.evaluation.routed.stream_eval import ROW_LABELS, run_stream_eval, stream_markdown

__all__ = ["ROW_LABELS", "run_stream_eval", "stream_markdown"]

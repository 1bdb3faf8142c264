"""Moved to :mod:`geomprompt.demo.routing`."""

from geomprompt.demo.routing import stream_summary, validation_scenes

__all__ = ["stream_summary", "validation_scenes"]

"""Moved to :mod:`geomprompt.reports.stream_figure` (the colours: :mod:`~.overlay`)."""

from geomprompt.reports.stream_figure import stream_figure
from geomprompt.routing.overlay import ROUTE_COLOURS

__all__ = ["ROUTE_COLOURS", "stream_figure"]

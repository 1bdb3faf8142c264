"""Kept for :mod:`geomprompt.predict.pipeline` until it imports
:mod:`geomprompt.export.runner` (where :class:`~geomprompt.export.runner.GraphRunner`,
``BACKENDS`` and ``check_backend`` live); this module then goes."""

from __future__ import annotations

import os

from torch import nn

from geomprompt.export.runner import BACKENDS, check_backend
from geomprompt.export.runner import GraphRunner as _GraphRunner

__all__ = ["BACKENDS", "GraphRunner", "check_backend"]


def GraphRunner(  # noqa: N802 - the class's old call form, ``(wrapper, backend, precision, graph)``
    wrapper: nn.Module | None,
    backend: str,
    precision: str = "fp32",
    graph: str | os.PathLike | None = None,
) -> _GraphRunner:
    """``GraphRunner(graph if graph is given else wrapper, backend, precision)``."""
    return _GraphRunner(wrapper if graph is None else graph, backend, precision)

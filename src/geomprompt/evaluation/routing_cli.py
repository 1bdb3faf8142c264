"""Moved to :mod:`geomprompt.evaluation.routed.commands` (``fit-router``, ``stream-eval``)."""

from geomprompt.evaluation.routed.commands import COMMANDS

__all__ = ["COMMANDS"]

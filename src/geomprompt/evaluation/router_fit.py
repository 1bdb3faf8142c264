"""Moved to :mod:`geomprompt.evaluation.routed.fit`."""

from geomprompt.evaluation.routed.fit import fit_router, validation_images

__all__ = ["fit_router", "validation_images"]

"""Depth sources the paper compares GeomPrompt with: monocular depth estimators and handcrafted
pseudo-depth controls, and the registry of every depth source (:mod:`.sources`: name, label,
group, description), which the evaluation, the reports and the demo read.

Importing the package is light: the controls (OpenCV) load on first use and the estimators import
their heavy dependencies only when built.
"""

from geomprompt.baselines.sources import (
    SOURCES,
    DepthSourceInfo,
    source_info,
    source_label,
    source_names,
)
from geomprompt.lazy import lazy_attributes

__all__ = [
    "HANDCRAFTED",
    "SOURCES",
    "DepthSourceInfo",
    "HandcraftedParams",
    "handcrafted_depth",
    "minmax_to_u8",
    "source_info",
    "source_label",
    "source_names",
]

_HANDCRAFTED_NAMES = ("HANDCRAFTED", "HandcraftedParams", "handcrafted_depth", "minmax_to_u8")


__getattr__, __dir__ = lazy_attributes(
    __name__, dict.fromkeys(_HANDCRAFTED_NAMES, "handcrafted"), __all__
)

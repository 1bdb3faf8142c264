"""Depth sources the paper compares GeomPrompt with: monocular depth estimators and handcrafted
pseudo-depth controls. The estimators import their heavy dependencies only when built."""

from geomprompt.baselines.handcrafted import (
    HANDCRAFTED,
    HandcraftedParams,
    handcrafted_depth,
    minmax_to_u8,
)

__all__ = ["HANDCRAFTED", "HandcraftedParams", "handcrafted_depth", "minmax_to_u8"]

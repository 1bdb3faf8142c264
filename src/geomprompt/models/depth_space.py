"""The depth space the prompt modules and DFormer share: 8-bit depth <-> normalised depth.

Depth on the 8-bit scale (0..255, near = 0) maps to DFormer's normalised depth,
``(d/255 - 0.48)/0.28`` on three channels; prompts live in that space for every segmenter
(:mod:`geomprompt.models.segmenter` converts them to GeminiFusion's ``d/255``).
"""

from __future__ import annotations

import torch
from torch import Tensor

from geomprompt.constants import DEPTH_MEAN, DEPTH_STD

__all__ = ["normalise_depth", "prompt_to_depth"]


def normalise_depth(depth: Tensor, dtype: torch.dtype | None = None) -> Tensor:
    """8-bit-scale depth to the normalised depth: ``(B,1|3,H,W) -> (B,3,H,W)``.

    Args:
        depth: 0..255, uint8 or float.
        dtype: the result's dtype (default: the input's floating dtype, float32 for integers).
    """
    if depth.ndim != 4 or depth.shape[1] not in (1, 3):
        raise ValueError(
            f"depth must be (B,1,H,W) or (B,3,H,W) on the 0..255 scale, got {tuple(depth.shape)}"
        )
    if dtype is not None:
        depth = depth.to(dtype)
    elif not depth.is_floating_point():
        depth = depth.float()
    return (depth.expand(-1, 3, -1, -1) / 255.0 - DEPTH_MEAN) / DEPTH_STD


def prompt_to_depth(prompt: Tensor) -> Tensor:
    """A normalised prompt back on the 8-bit scale (float, not clamped): same shape."""
    return (prompt * DEPTH_STD + DEPTH_MEAN) * 255.0

"""Depth corruptions of the GeomPrompt paper (section 4.4; definitions in docs/corruptions.md).

Two implementations of one definition: :func:`corrupt` (numpy, bit-exact with the authors' code,
one ``(H,W)`` uint8 map at a time) and :func:`corrupt_batch` (torch, vectorised over a batch, any
device). :class:`CorruptionSampler` draws the Recovery training corruptions; :func:`eval_rng` gives
the per-image evaluation generator.

Example:
    >>> import numpy as np
    >>> from geomprompt.corruptions import corrupt, eval_rng
    >>> d = np.full((48, 64), 128, np.uint8)
    >>> corrupt(d, "noise", 0.9, eval_rng(0)).shape
    (48, 64)
"""

from geomprompt.corruptions.batched import corrupt_batch
from geomprompt.corruptions.exact import (
    CORRUPTIONS,
    check_severity,
    corrupt,
    list_corruptions,
    to_uint8_depth,
)
from geomprompt.corruptions.sampling import EVAL_SEED, CorruptionSampler, CorruptionSpec, eval_rng

__all__ = [
    "CORRUPTIONS",
    "EVAL_SEED",
    "CorruptionSampler",
    "CorruptionSpec",
    "check_severity",
    "corrupt",
    "corrupt_batch",
    "eval_rng",
    "list_corruptions",
    "to_uint8_depth",
]

"""Sensor depth in metric units, and the *depth encoding* that turns it into the depth a
segmenter checkpoint was trained on.

Two steps, kept apart:

1. :func:`metric_depth` decodes what a sensor stores into ``(H, W)`` float32 metres with NaN
   holes: ``16UC1`` / ``mono16`` / uint16 arrays are millimetres, ``32FC1`` / float arrays are
   metres, any other unit takes ``scale`` (metres per stored unit). 0, NaN and inf are holes.
2. :func:`encode_depth` turns metric depth into a checkpoint's input. The one encoding today is
   ``minmax8``: 8-bit, min-max normalised per image over the valid pixels, near = 0, far = 255,
   holes 0; the encoding of the official SUN RGB-D / NYUv2 checkpoints and of this package's
   datasets (:func:`geomprompt.data.synth.render.depth_to_uint8` gives the same bytes on depth
   without holes).

Which decoding applies where (recordings, ``predict --depth`` files, datasets) is said in one
place: docs/recordings.md, "Depth units and encoding".
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "DEFAULT_ENCODING",
    "ENCODINGS",
    "check_encoding",
    "check_not_negative",
    "encode_depth",
    "hole_fraction",
    "metric_depth",
    "minmax8",
]

#: Depth encodings a checkpoint can be trained on.
ENCODINGS: tuple[str, ...] = ("minmax8",)
#: The encoding of the official checkpoints and of every checkpoint this package trains so far.
DEFAULT_ENCODING = "minmax8"
#: Metres per stored unit when no scale is given: integers are millimetres, floats metres.
_INT_SCALE, _FLOAT_SCALE = 1e-3, 1.0


def check_encoding(name: str) -> str:
    """``name`` when it is a known encoding, else a ``ValueError`` naming the known ones."""
    if name not in ENCODINGS:
        raise ValueError(
            f"--depth-encoding {name!r} is not known: choose one of {', '.join(ENCODINGS)}"
        )
    return name


def metric_depth(stored: np.ndarray, scale: float | None = None) -> np.ndarray:
    """A sensor's stored depth -> ``(H, W)`` float32 metres, holes NaN.

    Args:
        stored: ``(H, W)`` (or ``(H, W, 1)``) integer depth (millimetres unless ``scale``) or
            float depth (metres unless ``scale``); 0, NaN and inf are holes.
        scale: metres per stored unit (``None``: 0.001 for integers, 1 for floats).

    Raises:
        ValueError: not a one-channel map, or a dtype that holds no depth (bool, uint8: 8-bit
            depth is already encoded, see :func:`geomprompt.data.dataset.decode_depth`).
    """
    d = np.asarray(stored)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"metric depth must be an (H, W) map, got shape {d.shape}")
    floating = np.issubdtype(d.dtype, np.floating)
    if not floating and not (np.issubdtype(d.dtype, np.integer) and d.dtype.itemsize > 1):
        raise ValueError(
            f"depth of dtype {d.dtype} holds no metric units: expected 16-bit millimetres "
            "(16UC1) or float metres (32FC1)"
        )
    if scale is None:
        scale = _FLOAT_SCALE if floating else _INT_SCALE
    if not scale > 0:
        raise ValueError(f"--depth-scale must be > 0 metres per unit, got {scale}")
    metres = d.astype(np.float32) * np.float32(scale) if scale != 1.0 else d.astype(np.float32)
    check_not_negative(metres)
    metres[~np.isfinite(metres) | (metres <= 0)] = np.nan
    return metres


def check_not_negative(depth: np.ndarray) -> None:
    """A ``ValueError`` when every valid value of ``depth`` (finite, non-zero) is negative: a
    map of negated distances (e.g. camera z pointing backwards), which would read as all holes."""
    d = np.asarray(depth)
    if d.dtype.kind not in "fi" or d.size == 0:
        return
    valid = d[np.isfinite(d) & (d != 0)]
    if valid.size and valid.max() < 0:
        raise ValueError(
            f"depth holds only negative values ({valid.min():g}..{valid.max():g}): depth must be "
            "positive distances in front of the camera (0 or NaN for holes); negate the map "
            "if it stores -z"
        )


def hole_fraction(metres: np.ndarray) -> float:
    """The share of holes (NaN, inf or <= 0) in a metric map, 0..1."""
    m = np.asarray(metres)
    return float((~(np.isfinite(m) & (m > 0))).mean()) if m.size else 1.0


def minmax8(depth: np.ndarray) -> np.ndarray:
    """``(H, W)`` float depth (any unit, holes NaN/inf/<= 0) -> ``(H, W)`` uint8: per-image
    min-max over the valid pixels, near = 0, far = 255, holes 0; all zeros without a valid
    pixel. Arithmetic in ``depth``'s own dtype, so float32 metres without holes give the bytes
    of :func:`geomprompt.data.synth.render.depth_to_uint8`."""
    valid = np.isfinite(depth) & (depth > 0)
    out = np.zeros(depth.shape, np.uint8)
    if not valid.any():
        return out
    v = depth[valid]
    lo, hi = float(v.min()), float(v.max())
    scaled = (v - lo) / max(hi - lo, 1e-6) * 255.0
    out[valid] = np.clip(np.round(scaled), 0, 255).astype(np.uint8)
    return out


def encode_depth(metres: np.ndarray, encoding: str = DEFAULT_ENCODING) -> np.ndarray:
    """Metric ``(H, W)`` depth (NaN holes) -> the ``(H, W)`` uint8 input of a checkpoint
    trained on ``encoding`` (:data:`ENCODINGS`).

    Raises:
        ValueError: not an ``(H, W)`` (or ``(H, W, 1)``) map, or only negative values.
    """
    check_encoding(encoding)
    d = np.asarray(metres)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(
            f"encode_depth takes one (H, W) map of metres, got shape {d.shape}: pass one "
            "channel (a colour picture of depth is no metric depth)"
        )
    check_not_negative(d)
    return minmax8(d)

"""The depth-corruption suite, exact numpy path (bit-exact with the authors' code).

Reimplements the seven depth corruptions of "GeomPrompt" (paper, sections 4.1 and 4.4) as
released in the authors' repository kja7/geomprompt (MIT licence); see docs/corruptions.md.

Every corruption takes a single-channel uint8 depth ``(H,W)`` and a severity in [0, 1] (others
are refused, as by the command-line flags),
computes in float32, clips to [0, 255] and casts to uint8 (truncation, like ``astype``). The
order of the draws from ``rng`` is part of the definition. The parameter formulas
(:func:`quantize_bins`, :func:`hole_count`, ...) are shared with the batched torch path.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

__all__ = [
    "CORRUPTIONS",
    "band_count",
    "blur_kernel",
    "check_depth",
    "check_name",
    "check_severity",
    "corrupt",
    "dropout_probability",
    "hole_count",
    "hole_size_range",
    "list_corruptions",
    "noise_sigma",
    "quantize_bins",
    "to_uint8_depth",
]

#: The seven corruptions, in the authors' order.
CORRUPTIONS: tuple[str, ...] = (
    "quantize",
    "hole",
    "dropout",
    "noise",
    "blur",
    "banding",
    "scale_shift",
)


def list_corruptions() -> list[str]:
    """Names accepted by :func:`corrupt`, in the authors' order."""
    return list(CORRUPTIONS)


def check_severity(severity: float) -> float:
    """Severity as a float in [0, 1]; anything else (NaN, 2, -0.1) raises ``ValueError``, the
    rule of the command-line flags too."""
    try:
        s = float(severity)
    except (TypeError, ValueError) as err:
        raise ValueError(f"severity must be a real number in [0, 1], got {severity!r}") from err
    if math.isnan(s):
        raise ValueError("severity is NaN; pass a number in [0, 1]")
    if not 0.0 <= s <= 1.0:
        raise ValueError(
            f"severity {s:g} is outside [0, 1]: the corruptions are defined from 0 (none) to 1 "
            "(the strongest); pass a number in [0, 1]"
        )
    return s


# ----------------------------------------------------------------- parameter formulas
def quantize_bins(s: float) -> int:
    """Number of quantisation levels: ``max(2, round(64 - 60 s))``."""
    return max(2, round(64 - 60 * s))


def hole_count(s: float) -> int:
    """Number of rectangles: ``max(1, round(2 + 18 s))``."""
    return max(1, round(2 + 18 * s))


def hole_size_range(size: int, s: float) -> tuple[int, int]:
    """Half-open range ``[lo, hi)`` of a rectangle side along an axis of length ``size``."""
    return max(4, int(0.02 * size)), max(5, int((0.06 + 0.22 * s) * size))


def dropout_probability(s: float) -> float:
    """Per-pixel probability of being zeroed: ``0.01 + 0.39 s``."""
    return 0.01 + 0.39 * s


def noise_sigma(s: float) -> float:
    """Standard deviation of the additive Gaussian noise: ``2 + 34 s`` (8-bit levels)."""
    return 2.0 + 34.0 * s


def blur_kernel(s: float) -> int:
    """Odd box-filter size: ``round(1 + 8 s)`` made odd; 1 means unchanged."""
    k = max(1, round(1 + 8 * s))
    return k + 1 if k % 2 == 0 else k


def band_count(s: float) -> int:
    """Number of horizontal bands: ``max(2, round(4 + 20 s))``."""
    return max(2, round(4 + 20 * s))


# ----------------------------------------------------------------- the corruptions
# Each takes the float32 depth (H,W), the checked severity and the rng; returns float32 (H,W).
def _quantize(d: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    levels = quantize_bins(s) - 1
    return np.round(d / 255.0 * levels) / float(levels) * 255.0


def _hole(d: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    out = d.copy()
    h, w = out.shape
    h_lo, h_hi = hole_size_range(h, s)
    w_lo, w_hi = hole_size_range(w, s)
    for _ in range(hole_count(s)):
        rect_h = int(rng.integers(h_lo, h_hi))
        rect_w = int(rng.integers(w_lo, w_hi))
        top = int(rng.integers(0, max(1, h - rect_h + 1)))
        left = int(rng.integers(0, max(1, w - rect_w + 1)))
        out[top : top + rect_h, left : left + rect_w] = 0.0
    return out


def _dropout(d: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    out = d.copy()
    out[rng.random(d.shape) < dropout_probability(s)] = 0.0
    return out


def _noise(d: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    return d + rng.normal(0.0, noise_sigma(s), size=d.shape).astype(np.float32)


def _blur(d: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    k = blur_kernel(s)
    if k <= 1:
        return d
    r = k // 2
    padded = np.pad(d, ((r, r), (r, r)), mode="edge")
    # Integral image with a leading zero row/column, accumulated in float32 like the original.
    integral = np.pad(padded, ((1, 0), (1, 0))).cumsum(axis=0).cumsum(axis=1)
    window = integral[k:, k:] - integral[:-k, k:] - integral[k:, :-k] + integral[:-k, :-k]
    return (window / float(k * k)).astype(np.float32)


def _banding(d: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    out = d.copy()
    h = out.shape[0]
    n = band_count(s)
    band_h = max(1, h // n)
    for i in range(n):
        top = i * band_h
        bottom = h if i == n - 1 else (i + 1) * band_h
        offset = float(rng.uniform(-25.0 * s, 25.0 * s))
        scale = float(rng.uniform(1.0 - 0.2 * s, 1.0 + 0.2 * s))
        out[top:bottom] = out[top:bottom] * scale + offset
    return out


def _scale_shift(d: np.ndarray, s: float, rng: np.random.Generator) -> np.ndarray:
    scale = float(rng.uniform(1.0 - 0.35 * s, 1.0 + 0.35 * s))
    shift = float(rng.uniform(-50.0 * s, 50.0 * s))
    return d * scale + shift


_KINDS: dict[str, Callable[[np.ndarray, float, np.random.Generator], np.ndarray]] = {
    "quantize": _quantize,
    "hole": _hole,
    "dropout": _dropout,
    "noise": _noise,
    "blur": _blur,
    "banding": _banding,
    "scale_shift": _scale_shift,
}


def check_name(name: str) -> str:
    """``name`` if it is one of :data:`CORRUPTIONS`, else a ``ValueError`` listing them."""
    if name not in _KINDS:
        raise ValueError(f"unknown corruption {name!r}; valid choices: {', '.join(CORRUPTIONS)}")
    return name


def check_depth(depth_u8: np.ndarray) -> None:
    """Raise a ``ValueError`` unless ``depth_u8`` is a non-empty ``(H,W)`` uint8 array."""
    if not isinstance(depth_u8, np.ndarray):
        raise ValueError(
            f"depth_u8 must be a numpy array (H,W) of dtype uint8, got {type(depth_u8).__name__}"
        )
    if depth_u8.dtype != np.uint8:
        nan = ""
        if np.issubdtype(depth_u8.dtype, np.floating) and np.isnan(depth_u8).any():
            nan = " and it carries NaN values (fill them, e.g. with 0 = missing, first)"
        raise ValueError(
            f"depth_u8 must have dtype uint8, got {depth_u8.dtype}{nan}; convert 16-bit depth "
            "with to_uint8_depth(), or 0..255 floats with np.clip(d, 0, 255).astype(np.uint8)"
        )
    if depth_u8.ndim != 2:
        raise ValueError(
            f"depth_u8 must be single-channel (H,W), got shape {depth_u8.shape}; "
            "take one channel (d[..., 0]) or corrupt images one at a time"
        )
    if depth_u8.size == 0:
        raise ValueError(f"depth_u8 is empty (shape {depth_u8.shape})")


def corrupt(
    depth_u8: np.ndarray, name: str, severity: float, seed: int | np.random.Generator = 0
) -> np.ndarray:
    """Apply one corruption to a single-channel 8-bit depth map.

    Args:
        depth_u8: depth ``(H,W)``, uint8, 0..255 (near = 0).
        name: one of :func:`list_corruptions`.
        severity: strength in [0, 1] (others raise ``ValueError``).
        seed: an integer (``numpy.random.default_rng(seed)``) or the generator the random
            corruptions draw from, in a fixed order (evaluation uses :func:`eval_rng`).

    Returns:
        The corrupted depth ``(H,W)``, uint8 (a new array).
    """
    check_depth(depth_u8)
    check_name(name)
    s = check_severity(severity)
    if isinstance(seed, (int, np.integer)) and not isinstance(seed, bool):
        rng = np.random.default_rng(int(seed))
    elif isinstance(seed, np.random.Generator):
        rng = seed
    else:
        raise ValueError(
            "seed must be an integer or a numpy.random.Generator (e.g. "
            f"numpy.random.default_rng(seed)), got {type(seed).__name__}"
        )
    out = _KINDS[name](depth_u8.astype(np.float32), s, rng)
    return np.clip(out, 0.0, 255.0).astype(np.uint8)


def to_uint8_depth(d16: np.ndarray) -> np.ndarray:
    """16-bit (or any numeric) depth to 8 bit: ``clip(d/256, 0, 255)`` in float32, truncated.

    uint8 input is returned as a copy, unchanged. Any shape is accepted.
    """
    d16 = np.asarray(d16)
    if d16.dtype == np.uint8:
        return d16.copy()
    if not (np.issubdtype(d16.dtype, np.integer) or np.issubdtype(d16.dtype, np.floating)):
        raise ValueError(f"depth must be an integer or float array, got dtype {d16.dtype}")
    d = d16.astype(np.float32) / 256.0
    if np.isnan(d).any():
        raise ValueError("depth carries NaN values; fill them (e.g. with 0 = missing) first")
    return np.clip(d, 0.0, 255.0).astype(np.uint8)

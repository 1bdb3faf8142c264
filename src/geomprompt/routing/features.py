"""Cheap statistics of one 8-bit depth map: what the health estimate looks at.

For the depth-failure-aware routing of this package (the corruptions are those of
"GeomPrompt", authors' code kja7/geomprompt, MIT; see docs/corruptions.md). Each statistic
answers to one corruption's fingerprint:

* zeros (``hole``, ``dropout``, and ``scale_shift`` clipping at 0): how many, how isolated
  (dropout zeros have non-zero neighbours, holes are blocks), how large the depth jumps at their
  border (holes and dropout cut anywhere, clipping borders on near values);
* levels (``quantize``): distinct values, empty bins inside the occupied range, and the median
  spacing of the occupied values (quantised maps occupy a regular comb);
* local noise (``noise``): the median absolute second difference, zero on planes;
* sharpness (``blur``): the energy of one-pixel steps against four-pixel steps, which falls
  when step edges become ramps;
* row steps (``banding``): jumps of the row-wise median that span the whole width;
* range (``scale_shift``): percentiles and clipping at 0 and 255, and the widest empty stretch
  of values between the median and the farthest depth (``top_gap``): a window or a doorway
  whose far depth sets the top of a per-image min-max map leaves the room in the low values
  with a gap above it, which a scaled map does not have.

All of it is numpy on the uint8 map (a few milliseconds at 480x640, see
:func:`geomprompt.evaluation.routed.latency.health_latency`).
"""

from __future__ import annotations

import numpy as np

__all__ = ["FEATURE_NAMES", "depth_features"]

#: The names of :func:`depth_features`' entries, in order.
FEATURE_NAMES: tuple[str, ...] = (
    "zero_fraction_log",
    "zero_isolated",
    "zero_blocky",
    "zero_border_jump",
    "full_fraction_log",
    "levels",
    "empty_bins",
    "level_gap_log",
    "p01",
    "p05",
    "p50",
    "p95",
    "p99",
    "top_gap",
    "noise_log",
    "noise_mean_log",
    "sharpness_x",
    "sharpness_y",
    "steps_strong",
    "row_step_max",
    "row_step_count",
    "row_step_spread",
)

#: Second differences larger than this belong to edges, not to noise.
_EDGE = 60.0


def _zeros(d: np.ndarray, rows: np.ndarray) -> list[float]:
    """Zero statistics; neighbourhoods are looked at around the sampled ``rows`` only."""
    z = d == 0
    n = float(np.count_nonzero(z))
    frac = n / z.size
    if n == 0 or d.shape[0] < 3:
        return [float(np.log10(1e-5)), 0.0, 0.0, 0.0]
    zc, up, down = z[rows, 1:-1], z[rows - 1, 1:-1], z[rows + 1, 1:-1]
    left, right = z[rows, :-2], z[rows, 2:]
    any_nb = up | down | left | right
    all_nb = up & down & left & right
    inner = max(1.0, float(zc.sum()))
    isolated = float((zc & ~any_nb).sum()) / inner
    blocky = float((zc & all_nb).sum()) / inner
    # depth across a zero/non-zero border (horizontal pairs): large for cuts, small for clipping
    a, b = d[rows, :-1], d[rows, 1:]
    border = (a == 0) ^ (b == 0)
    jump = float(np.maximum(a, b)[border].mean()) / 255.0 if border.any() else 0.0
    return [float(np.log10(frac + 1e-5)), isolated, blocky, jump]


def _histogram(d: np.ndarray) -> np.ndarray:
    """``(256,)`` counts of the values of a uint8 map (OpenCV's histogram: no int64 copy)."""
    import cv2

    return cv2.calcHist([d], [0], None, [256], [0, 256]).ravel()


def _levels(counts: np.ndarray) -> list[float]:
    nz = counts[1:]
    occupied = np.flatnonzero(nz)
    levels = float((counts > 0).sum()) / 256.0
    if occupied.size < 2:
        return [levels, 1.0, 8.0]
    span = nz[occupied[0] : occupied[-1] + 1]
    gap = float(np.median(np.diff(occupied)))
    return [levels, float((span == 0).mean()), float(np.log2(gap))]


def _percentiles(counts: np.ndarray) -> list[float]:
    """Percentiles 1, 5, 50, 95, 99 of the non-zero values, on 0..1, and the longest run of
    empty values between the median and the largest value, on 0..1."""
    cum = counts[1:].cumsum()
    if cum[-1] <= 0:
        return [0.0] * 6
    q = cum / cum[-1]
    out = [float(np.searchsorted(q, p) + 1) / 255.0 for p in (0.01, 0.05, 0.5, 0.95, 0.99)]
    median = int(np.searchsorted(q, 0.5)) + 1
    top = int(np.flatnonzero(counts)[-1])
    occupied = np.flatnonzero(counts[median : top + 1])
    gap = int(np.diff(occupied).max()) - 1 if occupied.size > 1 else 0
    return [*out, gap / 255.0]


def _noise(f: np.ndarray, valid: np.ndarray) -> list[float]:
    lap = np.abs(f[:, 2:] - 2.0 * f[:, 1:-1] + f[:, :-2])
    ok = valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2] & (lap < _EDGE)
    v = lap[ok]
    if v.size == 0:
        return [0.0, 0.0]
    return [float(np.log10(np.median(v) + 0.1)), float(np.log10(v.mean() + 0.1))]


def _sharpness(f: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """Along the last axis: ``log((16 E[d1**2] + 1) / (E[d4**2] + 1))`` over steps between
    valid pixels (high for sharp edges and noise, near 0 for ramps), and the share of
    one-pixel steps above 16 levels."""
    if f.shape[-1] < 6:
        return 0.0, 0.0
    d1 = f[..., 1:] - f[..., :-1]
    v1 = valid[..., 1:] & valid[..., :-1]
    d4 = f[..., 4:] - f[..., :-4]
    v4 = valid[..., 4:] & valid[..., :-4]
    n1, n4 = int(v1.sum()), int(v4.sum())
    if n1 == 0 or n4 == 0:
        return 0.0, 0.0
    d1 = d1[v1]
    e1 = float(np.dot(d1, d1)) / n1
    d4 = d4[v4]
    e4 = float(np.dot(d4, d4)) / n4
    ratio = float(np.log((16.0 * e1 + 1.0) / (e4 + 1.0)))
    return ratio, float((np.abs(d1) > 16).mean())


def _row_steps(f: np.ndarray, valid: np.ndarray) -> list[float]:
    """Jumps of the row-wise median of vertical differences against its neighbourhood
    (pairs touching a zero count as no step)."""
    h = f.shape[0]
    if h < 8:
        return [0.0, 0.0, 0.0]
    dy = np.where(valid[1:] & valid[:-1], f[1:] - f[:-1], 0.0)
    m = np.median(dy, axis=1)
    pad = np.pad(m, 3, mode="edge")
    local = np.median(np.lib.stride_tricks.sliding_window_view(pad, 7), axis=1)
    r = np.abs(m - local)
    spread = float(np.median(np.abs(m - np.median(m))))
    return [float(np.log10(r.max() + 0.1)), float((r > 2.5).sum()) / h * 8.0, spread]


#: Longest side of the sub-sampled maps the local statistics look at (rows for horizontal
#: statistics, columns for vertical ones).
_SAMPLES = 128


def depth_features(depth_u8: np.ndarray) -> np.ndarray:
    """The statistics of one depth map: ``(H,W)`` uint8 -> ``(F,)`` float32, named by
    :data:`FEATURE_NAMES` (``F = 22``)."""
    d = np.ascontiguousarray(depth_u8)
    if d.ndim != 2 or d.dtype != np.uint8 or min(d.shape) < 3:
        raise ValueError(f"depth_features takes an (H,W) uint8 map, got {d.dtype} {d.shape}")
    h, w = d.shape
    rows = np.arange(1, h - 1, max(1, -(-h // _SAMPLES)))
    by_row = d[rows].astype(np.float32)  # horizontal statistics on sampled rows (full width)
    by_col = d[:, :: max(1, -(-w // _SAMPLES))].astype(np.float32)  # vertical ones
    sx, strong_x = _sharpness(by_row, by_row > 0)
    by_col_t = np.ascontiguousarray(by_col.T)
    sy, strong_y = _sharpness(by_col_t, by_col_t > 0)
    counts = _histogram(d)
    values = [
        *_zeros(d, rows),
        float(np.log10(counts[255] / d.size + 1e-5)),
        *_levels(counts),
        *_percentiles(counts),
        *_noise(by_row, by_row > 0),
        sx,
        sy,
        0.5 * (strong_x + strong_y),
        *_row_steps(by_col, by_col > 0),
    ]
    return np.asarray(values, dtype=np.float32)

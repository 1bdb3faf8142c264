"""Depth failures on a sequence's stream, as a robot's depth camera shows them.

A stream alternates clean stretches (``ok``) with failure events, each separated from the next
by a clean stretch:

- a burst of *dropped* depth messages (no depth at all for those frames, mean length 3);
- a *degraded* episode (mean length 10, at least 3 frames) of one corruption kind
  (:func:`geomprompt.list_corruptions`) whose severity drifts smoothly from one value to another
  (a half cosine, at most 0.05 per frame on average).

Each degraded frame records the integer seed given to :func:`geomprompt.corrupt` on the clean
8-bit depth. Structured failures keep their pattern over an episode (``hole``, ``banding`` and
``scale_shift`` frames of one episode share a seed: a glass region, a calibration error); the
per-pixel ones (``dropout``, ``noise``) draw anew each frame. ``quantize`` and ``blur`` draw
nothing.

:func:`sensor_depth_mm` is the metric form of a degraded 8-bit map (see its docstring).

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geomprompt.corruptions import CORRUPTIONS

__all__ = ["HOLE_KINDS", "draw_depth_states", "sensor_depth_mm", "streamed_depth_u8"]

#: Mean lengths (frames) of a clean stretch, a drop burst and a degraded episode.
CLEAN_MEAN, DROP_MEAN, EPISODE_MEAN = 8.0, 3.0, 10.0
#: Share of failure events that are drop bursts (the rest are degraded episodes).
P_DROP = 0.35
#: Severity range of degraded episodes, and the most an episode drifts per frame on average.
SEVERITY_RANGE, DRIFT_PER_FRAME = (0.1, 1.0), 0.05
#: Corruptions whose pattern stays the same over an episode (one seed for all its frames).
PERSISTENT_KINDS = ("hole", "banding", "scale_shift")
#: Corruptions whose zeros are missing measurements (holes), not near depth.
HOLE_KINDS = ("hole", "dropout")


def _length(rng: np.random.Generator, mean: float, low: int) -> int:
    return max(low, int(rng.geometric(1.0 / mean)))


def _episode(rng: np.random.Generator, n: int) -> list[dict[str, Any]]:
    """``n`` degraded frames of one kind with a smoothly drifting severity."""
    kind = str(CORRUPTIONS[int(rng.integers(len(CORRUPTIONS)))])
    lo, hi = SEVERITY_RANGE
    s0 = float(rng.uniform(lo, hi))
    span = DRIFT_PER_FRAME * (n - 1)
    s1 = float(rng.uniform(max(lo, s0 - span), min(hi, s0 + span)))
    seed = int(rng.integers(0, 2**31 - n))
    out = []
    for t in range(n):
        ease = 0.5 - 0.5 * np.cos(np.pi * t / (n - 1))
        out.append(
            {
                "state": "degraded",
                "kind": kind,
                "severity": round(s0 + (s1 - s0) * float(ease), 4),
                "seed": seed if kind in PERSISTENT_KINDS else seed + t,
            }
        )
    return out


def draw_depth_states(rng: np.random.Generator, n: int) -> list[dict[str, Any]]:
    """The depth state of each of ``n`` frames (the ``"depth"`` records of ``sequences.json``).

    Returns:
        ``n`` dicts: ``{"state": "ok"}``, ``{"state": "dropped"}`` or ``{"state": "degraded",
        "kind": str, "severity": float, "seed": int}``; the stream starts clean.
    """
    out: list[dict[str, Any]] = []
    while len(out) < n:
        out += [{"state": "ok"} for _ in range(_length(rng, CLEAN_MEAN, 2))]
        if rng.random() < P_DROP:
            out += [{"state": "dropped"} for _ in range(_length(rng, DROP_MEAN, 1))]
        else:
            out += _episode(rng, _length(rng, EPISODE_MEAN, 3))
    return out[:n]


def streamed_depth_u8(clean_u8: np.ndarray, state: dict[str, Any]) -> np.ndarray | None:
    """The 8-bit depth a frame's stream carries: ``(H,W)`` uint8 clean depth -> the same map
    (``ok``), :func:`geomprompt.corrupt` of it with the record's kind, severity and seed
    (``degraded``), or ``None`` (``dropped``: no depth message)."""
    from geomprompt.corruptions import corrupt

    if state["state"] == "dropped":
        return None
    if state["state"] == "degraded":
        return corrupt(clean_u8, state["kind"], state["severity"], int(state["seed"]))
    if state["state"] != "ok":
        raise ValueError(f"unknown depth state {state['state']!r} (ok, dropped or degraded)")
    return clean_u8


def sensor_depth_mm(
    clean_mm: np.ndarray, degraded_u8: np.ndarray, kind: str | None = None
) -> np.ndarray:
    """The millimetre depth a sensor streams for a degraded 8-bit map.

    The inverse of the per-image min-max encoding with the clean frame's metric range:
    ``mm = round(lo + v / 255 * (hi - lo))``, ``lo``, ``hi`` the smallest and largest valid
    (non-zero) millimetre depth of ``clean_mm``; where ``kind`` is a hole-making corruption
    (:data:`HOLE_KINDS`) the zeros it wrote become holes (0 mm). Other zeros (e.g. noise clipped
    at 0) stay the nearest depth ``lo``.

    Args:
        clean_mm: ``(H,W)`` uint16, the clean depth in millimetres (0 = hole).
        degraded_u8: ``(H,W)`` uint8, the corrupted 8-bit depth (near = 0).
        kind: the corruption that made ``degraded_u8`` (``None``: the clean map).

    Returns:
        ``(H,W)`` uint16 millimetres, 0 = hole.
    """
    valid = clean_mm[clean_mm > 0]
    lo, hi = (float(valid.min()), float(valid.max())) if valid.size else (0.0, 0.0)
    mm = np.round(lo + degraded_u8.astype(np.float64) / 255.0 * (hi - lo))
    out = np.clip(mm, 1, 65535).astype(np.uint16)
    if kind in HOLE_KINDS:
        out[degraded_u8 == 0] = 0
    if not valid.size:
        out[:] = 0
    return out

"""Latency as bench measures it: round-robin timing of several callables, and its statistics."""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["latency_stats", "time_interleaved"]


def _timed_call(fn: Callable[[], Any], device: torch.device) -> float:
    """Milliseconds of one ``fn()``; CUDA events and synchronisation on GPU."""
    if device.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        torch.cuda.synchronize(device)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize(device)
        return float(start.elapsed_time(end))
    t0 = time.perf_counter()
    fn()
    return (time.perf_counter() - t0) * 1000.0


def time_interleaved(
    fns: dict[str, Callable[[], Any]],
    runs: int,
    warmup: int,
    device: torch.device,
    progress: Callable[[str], None] | None = None,
) -> dict[str, list[float]]:
    """Time several no-argument callables round-robin (one call of each per round).

    Interleaving makes the ratios between them robust to load that changes during the run (a
    shared CPU): every candidate sees the same conditions on average.

    Returns:
        ``{name: [ms per run]}`` (``runs`` values each, after ``warmup`` untimed calls each).
    """
    with torch.inference_mode():
        for name, fn in fns.items():
            if progress:
                progress(f"warm-up {name}")
            for _ in range(warmup):
                fn()
            if device.type == "cuda":
                torch.cuda.synchronize(device)
        times: dict[str, list[float]] = {name: [] for name in fns}
        for r in range(runs):
            if progress:
                progress(f"round {r + 1}/{runs}")
            for name, fn in fns.items():
                times[name].append(_timed_call(fn, device))
    return times


def latency_stats(ms: list[float]) -> dict[str, float]:
    """``{"median", "p90", "mean", "min", "runs"}`` of a list of milliseconds."""
    s = sorted(ms)
    p90 = s[min(len(s) - 1, max(0, int(round(0.9 * (len(s) - 1)))))]
    return {
        "median": statistics.median(s),
        "p90": p90,
        "mean": statistics.fmean(s),
        "min": s[0],
        "runs": len(s),
    }

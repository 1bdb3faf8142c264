"""Segmenting a robot recording frame by frame: :func:`run_recording`.

Each paired frame's metric depth is encoded for the segmenter
(:meth:`~geomprompt.predict.Pipeline.encode_depth`); a frame without paired depth goes in
without depth (GeomPrompt, or the router's answer to missing depth). The health check of
``route="auto"`` reads the *encoded* 8-bit map, the input its estimators were fitted on; the
share of holes in the metric depth is recorded next to it (``depth_holes``), so a record says
both what the sensor sent and what the router saw.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from geomprompt.depth_encoding import hole_fraction

__all__ = ["route_record", "run_recording"]


def route_record(frame: Any, result: Any, latency_ms: dict[str, float]) -> dict[str, Any]:
    """The JSON record of one frame: route, health (verdict, kind, score, reason), pairing, latency.

    Args:
        frame: the :class:`~geomprompt.recordings.RecordedFrame`.
        result: its :class:`~geomprompt.predict.PipelineResult`.
        latency_ms: ``{"read", "encode"}`` measured around the pipeline call.
    """
    health = result.health or {}
    stages = {**latency_ms, **{k: v for k, v in result.timings_ms.items() if k != "total"}}
    return {
        "stamp_ns": frame.stamp_ns,
        "stamps": frame.stamps,
        "route": result.route or result.depth_source,
        "health": {
            "verdict": health.get("health", {}).get("verdict"),
            "kind": health.get("health", {}).get("kind"),
            "score": health.get("health", {}).get("severity"),
            "reason": health.get("health", {}).get("reason"),
        },  # fmt: skip
        "depth_paired": frame.depth_paired,
        "depth_dt_ms": None if frame.depth_dt_ms is None else round(frame.depth_dt_ms, 3),
        "depth_holes": None if frame.depth_m is None else round(hole_fraction(frame.depth_m), 4),
        "latency_ms": {k: round(float(v), 3) for k, v in stages.items()},
    }


def run_recording(pipe: Any, reader: Any) -> Iterator[tuple[Any, Any, dict[str, Any]]]:
    """``(frame, result, record)`` for every frame of ``reader`` (a
    :class:`~geomprompt.recordings.RecordingReader`), with the routing hysteresis of a video
    (reset first)."""
    pipe.reset_sequence()
    frames = iter(reader)
    while True:
        t0 = time.perf_counter()
        frame = next(frames, None)
        if frame is None:
            return
        t1 = time.perf_counter()
        depth: np.ndarray | None = None
        if frame.depth_m is not None:
            depth = pipe.encode_depth(frame.depth_m)
        t2 = time.perf_counter()
        result = pipe(frame.rgb, depth, sequence=True)
        latency = {"read": (t1 - t0) * 1e3, "encode": (t2 - t1) * 1e3}
        yield frame, result, route_record(frame, result, latency)

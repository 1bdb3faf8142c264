"""What the health check costs next to GeomPrompt: :func:`health_latency`.

The per-frame health check (statistics + the health head, :mod:`geomprompt.routing.health`)
runs before every routed frame; GeomPrompt is the most expensive route. Both are timed on the
same machine, interleaved (one health check, one GeomPrompt forward, ...), at the same frame
size, batch 1, fp32 eager, and compared by their medians. ``geomprompt bench`` can report it by
calling this function (``benchmarks/bench_health.py`` runs it on its own).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = ["health_latency", "test_depth"]


def test_depth(size: tuple[int, int], seed: int = 0) -> np.ndarray:
    """A depth map ``(H,W)`` uint8 for timing: a floor plane, a wall and boxes (the statistics
    cost depends on the size, not on the scene)."""
    h, w = size
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    wall = 150.0 + 60.0 * xx / w + 30.0 * yy / h
    d = np.where(yy > 0.45 * h, 255.0 * (1.0 - (yy - 0.45 * h) / (0.55 * h)), wall)
    for _ in range(6):
        y0, x0 = int(rng.integers(0, h // 2)), int(rng.integers(0, w - w // 5))
        box = (slice(y0, y0 + h // 4), slice(x0, x0 + w // 6))
        d[box] = rng.uniform(30, 180) + 40.0 * (yy[box] - y0) / h + 20.0 * (xx[box] - x0) / w
    return np.clip(d, 1, 255).astype(np.uint8)


def _median_ms(times: list[float]) -> float:
    return round(1e3 * statistics.median(times), 3)


@torch.inference_mode()
def health_latency(
    size: tuple[int, int] = (480, 640),
    prompt: nn.Module | None = None,
    router: Any = None,
    runs: int = 10,
    warmup: int = 2,
    device: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Median latency of the health check and of GeomPrompt at ``size``, and their ratio.

    Args:
        size: ``(H, W)`` of the frame (a multiple of 32 for GeomPrompt).
        prompt: the GeomPrompt module (default: the paper's ``geomprompt_vits16``, random
            weights: latency does not depend on them).
        router: a :class:`~geomprompt.routing.router.Router` or its path (default: the
            statistics); every estimator it holds is timed, the one it uses is reported.
        runs, warmup: timed and untimed repetitions.
        device: where GeomPrompt runs (the health check is numpy on the CPU).

    Returns:
        ``{"size", "health_ms" (estimator -> ms), "health_check_ms", "geomprompt_ms",
        "ratio" (health / GeomPrompt), "threads", "prompt_model"}``.
    """
    from geomprompt import runtime
    from geomprompt.routing.router import load_router

    dev = runtime.resolve_device(device)
    r = load_router(router)
    if prompt is None:
        from geomprompt.models import create_model

        prompt = create_model("geomprompt_vits16")
    prompt = prompt.to(dev).eval()
    depth = test_depth(size)
    x = torch.randn(1, 3, *size, device=dev)
    names = list(r.estimators)
    times: dict[str, list[float]] = {n: [] for n in names}
    gp: list[float] = []
    for i in range(warmup + runs):
        for n in names:
            t0 = time.perf_counter()
            r.using(n).decide(depth, size)
            if i >= warmup:
                times[n].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        prompt(x)
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)
        if i >= warmup:
            gp.append(time.perf_counter() - t0)
    health = {n: _median_ms(t) for n, t in times.items()}
    gp_ms = _median_ms(gp)
    used = health[r.estimator]
    return {
        "size": list(size),
        "health_ms": health,
        "estimator": r.estimator,
        "health_check_ms": used,
        "geomprompt_ms": gp_ms,
        "ratio": round(used / gp_ms, 6) if gp_ms > 0 else None,
        "threads": torch.get_num_threads(),
        "prompt_model": f"{getattr(prompt, 'model_name', type(prompt).__name__)} "
        f"({type(getattr(prompt, 'encoder', None)).__name__}, "
        f"{sum(p.numel() for p in prompt.parameters()) / 1e6:.1f} M parameters)",
        "device": str(dev),
    }

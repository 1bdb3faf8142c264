"""The roofline of a bench run: this CPU's matrix-multiply peaks and each path's share of them.

* peaks, measured at each thread count: fp32 (the better of ``torch.mm`` and OpenVINO's fp32
  FullyConnected), bf16 (``torch.mm``) and INT8 (OpenVINO's u8 x i8 FullyConnected, the kernel
  NNCF's INT8 graphs run);
* each timed path's achieved multiply-adds per second as a fraction of the peak of its precision;
* the *ceiling*: the best peak over eager fp32 GeomPrompt's achieved rate, the largest speedup
  any path that does GeomPrompt's multiply-adds can have on this CPU (a path can only beat it by
  doing less work).
"""

from __future__ import annotations

import time
from typing import Any

import torch

__all__ = ["matmul_peak", "measure_peaks", "openvino_matmul_peak", "roofline"]


def matmul_peak(
    dtype: torch.dtype, threads: int, n: int = 1024, repeats: int = 8, target_s: float = 0.2
) -> float:
    """Best measured ``torch.mm`` throughput of two ``(n,n)`` matrices, in GMAC/s.

    Where one product of ``n`` would take over ``target_s`` (bf16 on a CPU without bf16
    hardware runs about 50-100x below fp32), ``n`` shrinks, to no less than 128, to a product
    of about ``target_s``, so the measurement takes a second or two instead of half a minute per
    thread count. Such a kernel is then measured on a smaller product (an emulated bf16
    kernel ran about 1.0 GMAC/s at n = 400-600 and 0.4 at n = 1024 on a 2-core AVX2 CPU): far
    below fp32 either way, which is all the roofline needs of it.
    """
    saved = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        with torch.inference_mode():
            small = min(n, 128)
            a = torch.randn(small, small).to(dtype)
            torch.mm(a, a)
            t0 = time.perf_counter()
            torch.mm(a, a)
            rate = small**3 / max(time.perf_counter() - t0, 1e-9)
            n = max(small, min(n, int((rate * target_s) ** (1 / 3))))
            a, b = torch.randn(n, n).to(dtype), torch.randn(n, n).to(dtype)
            torch.mm(a, b)
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                torch.mm(a, b)
                best = min(best, time.perf_counter() - t0)
    finally:
        torch.set_num_threads(saved)
    return n**3 / best / 1e9


def openvino_matmul_peak(
    precision: str, threads: int, n: int = 1024, repeats: int = 8
) -> float | None:
    """Best measured throughput of OpenVINO's CPU FullyConnected on ``(n,n) x (n,n)``, GMAC/s.

    ``precision``: ``"fp32"``, or ``"int8"`` (activations and weights through FakeQuantize, which
    OpenVINO's low-precision transformations run as a u8 x i8 kernel, as in NNCF's graphs).
    None when OpenVINO is not installed.
    """
    if precision not in ("fp32", "int8"):
        raise ValueError(f"precision {precision!r}: choose fp32 or int8")
    try:
        import numpy as np
        import openvino as ov
        import openvino.opset13 as ops
    except ImportError:
        return None

    def fake_quant(node: Any, levels: int) -> Any:
        lo, hi = (ops.constant(np.array(v, dtype=np.float32)) for v in (-4.0, 4.0))
        return ops.fake_quantize(node, lo, hi, lo, hi, levels)

    rng = np.random.default_rng(0)
    x = ops.parameter([n, n], np.float32, name="x")
    w = ops.constant(rng.standard_normal((n, n), dtype=np.float32))
    if precision == "int8":
        y = ops.matmul(fake_quant(x, 256), fake_quant(w, 255), False, True)
    else:
        y = ops.matmul(x, w, False, True)
    config = {"INFERENCE_NUM_THREADS": int(threads), "INFERENCE_PRECISION_HINT": "f32"}
    request = ov.Core().compile_model(ov.Model([y], [x]), "CPU", config).create_infer_request()
    feed = {0: rng.standard_normal((n, n), dtype=np.float32)}
    request.infer(feed)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        request.infer(feed)
        best = min(best, time.perf_counter() - t0)
    return n**3 / best / 1e9


def measure_peaks(threads: int) -> dict[str, float]:
    """The measured peaks of one thread count: ``{"fp32", "bf16"[, "int8"]}`` in GMAC/s."""
    ov_fp32 = openvino_matmul_peak("fp32", threads)
    peaks = {
        "fp32": max(matmul_peak(torch.float32, threads), ov_fp32 or 0.0),
        "bf16": matmul_peak(torch.bfloat16, threads),
    }
    int8 = openvino_matmul_peak("int8", threads) if ov_fp32 is not None else None
    if int8 is not None:
        peaks["int8"] = int8
    return peaks


def roofline(
    stages: dict[str, Any], macs: dict[str, float], peaks: dict[str, float]
) -> dict[str, Any]:
    """Achieved GMAC/s of each timed stage against the peak of its precision, and the ceiling.

    Args:
        stages: ``{"<model>:<path>": {"latency_ms": {"median": ...}}}`` of one thread count.
        macs: GMACs (with attention) per model key.
        peaks: measured peaks in GMAC/s (``fp32``, ``bf16``, optionally ``int8``).

    Returns:
        ``{"peak_gmacs": peaks, "paths": {key: {...}}, "ceiling": {...}}``; ``ceiling`` (when
        GeomPrompt's eager fp32 row was timed): ``max_speedup`` = best peak / eager's achieved.
    """
    out: dict[str, Any] = {"peak_gmacs": peaks, "paths": {}}
    for key, info in stages.items():
        model, path = key.split(":")[0], key.split(":")[-1]
        if model not in macs or "latency_ms" not in info:
            continue
        kind = next((k for k in ("bf16", "int8") if k in path and k in peaks), "fp32")
        achieved = macs[model] / (info["latency_ms"]["median"] / 1e3)
        out["paths"][key] = {
            "achieved_gmacs": achieved,
            "fraction_of_peak": achieved / peaks[kind],
            "peak": kind,
        }
    eager = out["paths"].get("geomprompt:eager_fp32")
    if eager:
        best = max(peaks, key=lambda k: peaks[k])
        out["ceiling"] = {
            "peak": best,
            "eager_fp32_gmacs": eager["achieved_gmacs"],
            "max_speedup": peaks[best] / eager["achieved_gmacs"],
        }
    return out

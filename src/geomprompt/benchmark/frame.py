"""What a robot pays per camera frame: prompt, segmenter and both end to end, and a roofline.

Part of the reimplementation of "GeomPrompt" (authors' code kja7/geomprompt, MIT licence). For
each frozen segmenter of a bench run (DFormer-Base, GeminiFusion MiT-B3):

* depth from GeomPrompt (eager fp32, and its fastest kept path) or from Depth Anything V2 ViT-B
  (eager fp32, and its fastest path: the alternative a user would build; with random weights its
  INT8 accuracy cannot be judged, so its fastest path is taken as measured, which can only favour
  it), each followed by the segmenter on its fastest exact engine (eager fp32 or OpenVINO fp32,
  equal to 1e-4);
* the prompt alone, the segmenter alone and the two end to end (the DA2 rows include resizing the
  frame to DA2's input and turning its inverse depth into the segmenter's depth input), at each
  thread count (``1`` and all cores by default);
* the roofline: the machine's matrix-multiply peak measured here at each thread count (fp32: the
  better of ``torch.mm`` and OpenVINO's fp32 FullyConnected; bf16: ``torch.mm``; INT8: OpenVINO's
  u8 x i8 FullyConnected, the kernel NNCF's INT8 graphs run), each path's achieved multiply-adds
  per second as a fraction of the peak of its precision, and the *ceiling*: the best peak over
  eager fp32's achieved rate, the largest speedup any path that does GeomPrompt's multiply-adds
  can have on this CPU (a path can only beat it by doing less work).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geomprompt.benchmark.fast import latency_stats, time_interleaved

__all__ = ["matmul_peak", "openvino_matmul_peak", "roofline", "run_frame_bench"]

#: The DA2 paths tried for its fastest path (timing only: random weights).
DA2_PATHS: tuple[str, ...] = ("eager_fp32", "openvino_fp32", "openvino_int8")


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


def _peaks(threads: int) -> dict[str, float]:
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


def _rethread(fn: Callable[..., Tensor], threads: int | None) -> Callable[..., Tensor]:
    """The same path with OpenVINO compiled for ``threads`` (torch paths follow
    ``torch.set_num_threads``)."""
    make = getattr(fn, "make", None)
    return make(threads) if make is not None else fn


def _da2_path(name: str, model: nn.Module, x: Tensor, threads: int | None):
    """DA2 as ``fn(pixels) -> (1,h,w)`` inverse depth by ``name`` (OpenVINO converts the
    PyTorch model directly: timing only)."""
    if name == "eager_fp32":
        return lambda p: model(pixel_values=p).predicted_depth
    import openvino as ov

    from geomprompt.export import openvino as gov

    class _Wrap(nn.Module):
        def __init__(self, m: nn.Module) -> None:
            super().__init__()
            self.m = m

        def forward(self, p: Tensor) -> Tensor:
            return self.m(pixel_values=p).predicted_depth

    with torch.no_grad():
        om = ov.convert_model(_Wrap(model).eval(), example_input=x)
    om.reshape(list(x.shape))  # one input: its static shape
    if name == "openvino_int8":
        calib = [[torch.randn(x.shape, generator=torch.Generator().manual_seed(i)).numpy()]
                 for i in range(8)]  # fmt: skip
        om = gov.quantize_int8(om, calib)

    def make(t: int | None):
        runner = gov.OpenVinoRunner(om, "fp32", t)
        return lambda p: torch.from_numpy(runner(p.detach().float().numpy()))

    fn = make(threads)
    fn.make = make  # type: ignore[attr-defined]
    return fn


def _da2_to_prompt(inv: Tensor, hw: tuple[int, int]) -> Tensor:
    """DA2 inverse depth ``(1,h,w)`` -> the segmenter's depth input ``(1,3,H,W)``: resized,
    inverted and min-max scaled to 0..255 as the da2 depth source does, then normalised."""
    from geomprompt.models.depth_space import normalise_depth

    x = F.interpolate(inv.float()[:, None], size=hw, mode="bilinear", align_corners=True)
    x = (x - x.amin()) / (x.amax() - x.amin()).clamp_min(1e-6)
    depth = 1.0 / x.clamp_min(0.01)
    depth = (depth - depth.amin()) / (depth.amax() - depth.amin()).clamp_min(1e-6)
    return normalise_depth(depth * 255.0)


def _segmenter_engines(seg: nn.Module, rgb: Tensor, threads: int | None, seed: int):
    """``{"torch": fn, "openvino": fn}``: ``fn(rgb, prompt) -> logits`` at fp32."""
    from geomprompt import runtime
    from geomprompt.export import openvino as gov
    from geomprompt.export.onnx import SegmentOnnxModel
    from geomprompt.models.segmenter import FrozenSegmenter

    frozen = seg if isinstance(seg, FrozenSegmenter) else FrozenSegmenter(seg)
    frozen = frozen.eval()

    def eager(x: Tensor, prompt: Tensor) -> Tensor:
        torch.manual_seed(runtime.eval_seed(seed))
        return frozen(x, prompt=prompt)

    engines: dict[str, Any] = {"torch": eager}
    wrapper = SegmentOnnxModel(None, frozen, seed=runtime.eval_seed(seed))
    om = gov.to_openvino(wrapper, tuple(rgb.shape[-2:]))
    shape = {"rgb": tuple(rgb.shape), "prompt": tuple(rgb.shape)}

    def make(t: int | None):
        runner = gov.OpenVinoRunner(om, "fp32", t, shape)
        return lambda x, p: torch.from_numpy(runner(x.numpy(), p.float().numpy()))

    engines["openvino"] = make(threads)
    engines["openvino"].make = make  # type: ignore[attr-defined]
    return engines


def run_frame_bench(
    prompt_paths: dict[str, Callable[..., Tensor]],
    rgb: Tensor,
    segmenters: dict[str, nn.Module],
    da2: tuple[nn.Module, Tensor] | None,
    thread_counts: list[int],
    runs: int,
    warmup: int,
    macs: dict[str, float],
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Time the whole frame (see the module docstring).

    Args:
        prompt_paths: ``{"eager_fp32": fn, <fastest>: fn}``: GeomPrompt paths ``rgb -> prompt``.
        rgb: the frame ``(1,3,H,W)`` (normalised, padded to 32).
        segmenters: ``{key: segmenter module}`` (random or given weights).
        da2: ``(model, pixels (1,3,h,w))`` of DA2 ViT-B, or None.
        thread_counts: e.g. ``[1, 2]``.
        runs, warmup: timed and untimed calls per callable.
        macs: GMACs (with attention) per stage key (``geomprompt``, ``da2_vitb``, segmenters).
        seed: DFormer's NMF seed.
        progress: status lines.

    Returns:
        ``{"threads": {t: {"stages": {...}, "frames": [...]}}, "roofline": {...}}``.
    """
    say = progress or (lambda _msg: None)
    hw = tuple(rgb.shape[-2:])
    saved = torch.get_num_threads()
    say("building the segmenters' OpenVINO graphs and DA2's paths")
    engines = {k: _segmenter_engines(m, rgb, None, seed) for k, m in segmenters.items()}
    da2_fns = {}
    if da2 is not None:
        for name in DA2_PATHS:
            try:
                da2_fns[name] = _da2_path(name, da2[0], da2[1], None)
            except Exception as err:  # a path this machine cannot run
                say(f"DA2 {name} unavailable: {type(err).__name__}: {str(err)[:120]}")
    out: dict[str, Any] = {"threads": {}, "roofline": {}}
    for t in thread_counts:
        say(f"whole frame at {t} thread(s)")
        torch.set_num_threads(t)
        try:
            out["threads"][str(t)] = _time_threads(
                t, prompt_paths, rgb, hw, engines, da2_fns, da2, runs, warmup, say
            )
        finally:
            torch.set_num_threads(saved)
        stages = out["threads"][str(t)]["stages"]
        out["roofline"][str(t)] = roofline(stages, macs, _peaks(t))
    return out


def _time_threads(t, prompt_paths, rgb, hw, engines, da2_fns, da2, runs, warmup, say):
    fns: dict[str, Callable[[], Any]] = {}
    prompt_at = {n: _rethread(fn, t) for n, fn in prompt_paths.items()}
    seg_at = {k: {e: _rethread(f, t) for e, f in eng.items()} for k, eng in engines.items()}
    da2_at = {n: _rethread(f, t) for n, f in da2_fns.items()}
    with torch.inference_mode():
        prompt0 = prompt_paths["eager_fp32"](rgb).float()
    for n, fn in prompt_at.items():
        fns[f"geomprompt:{n}"] = lambda fn=fn: fn(rgb)
    for n, fn in da2_at.items():
        fns[f"da2_vitb:{n}"] = lambda fn=fn: fn(da2[1])
    for k, eng in seg_at.items():
        for e, fn in eng.items():
            fns[f"{k}:{e}"] = lambda fn=fn: fn(rgb, prompt0)
    times = time_interleaved(fns, runs, warmup, torch.device("cpu"), progress=say)
    stages = {k: {"latency_ms": latency_stats(v)} for k, v in times.items()}

    def med(key: str) -> float:
        return stages[key]["latency_ms"]["median"]

    fast_prompt = next((n for n in prompt_at if n != "eager_fp32"), "eager_fp32")
    da2_fast = min(da2_at, key=lambda n: med(f"da2_vitb:{n}")) if da2_at else None
    combos: dict[str, Callable[[], Any]] = {}
    meta: dict[str, dict[str, Any]] = {}
    pixels = da2[1] if da2 is not None else None
    for k, eng in seg_at.items():
        seg_fast = min(eng, key=lambda e: med(f"{k}:{e}"))
        rows = [("geomprompt", "eager_fp32", "torch"), ("geomprompt", fast_prompt, seg_fast)]
        if da2_fast is not None:
            rows += [("da2_vitb", "eager_fp32", "torch"), ("da2_vitb", da2_fast, seg_fast)]
        for depth, path, engine in rows:
            name = f"{depth}:{path}+{k}:{engine}"
            seg_fn = eng[engine]
            if depth == "geomprompt":
                p_fn = prompt_at[path]
                combos[name] = lambda p_fn=p_fn, seg_fn=seg_fn: seg_fn(rgb, p_fn(rgb).float())
            else:
                d_fn = da2_at[path]

                def e2e(d_fn=d_fn, seg_fn=seg_fn):
                    return seg_fn(rgb, _da2_to_prompt(d_fn(_resize(rgb, pixels)), hw))

                combos[name] = e2e
            meta[name] = {"depth": depth, "path": path, "segmenter": k, "engine": engine}
    say(f"timing {len(combos)} end-to-end frames at {t} thread(s)")
    times = time_interleaved(combos, runs, warmup, torch.device("cpu"), progress=say)
    frames = []
    for name, m in meta.items():
        frames.append(
            {
                **m,
                "prompt_ms": med(f"{m['depth']}:{m['path']}"),
                "segmenter_ms": med(f"{m['segmenter']}:{m['engine']}"),
                "end_to_end_ms": latency_stats(times[name]),
            }
        )
    return {"stages": stages, "frames": frames, "da2_fastest": da2_fast}


def _resize(rgb: Tensor, like: Tensor) -> Tensor:
    """The frame resized to DA2's input size (bicubic, as its processor)."""
    return F.interpolate(rgb, size=like.shape[-2:], mode="bicubic", align_corners=False)


def frame_summary(frame: dict[str, Any], segmenter: str = "dformer_base") -> dict[str, Any]:
    """The must-show numbers at the most threads: GeomPrompt (fastest path) + ``segmenter``
    end to end, DA2 ViT-B (its fastest path) + ``segmenter``, and their ratio."""
    threads = max(frame["threads"], key=int)
    rows = [r for r in frame["threads"][threads]["frames"] if r["segmenter"] == segmenter]
    gp = [r for r in rows if r["depth"] == "geomprompt" and r["path"] != "eager_fp32"]
    gp = gp or [r for r in rows if r["depth"] == "geomprompt"]
    da2 = [r for r in rows if r["depth"] == "da2_vitb" and r["path"] != "eager_fp32"]
    da2 = da2 or [r for r in rows if r["depth"] == "da2_vitb"]
    out: dict[str, Any] = {"threads": int(threads), "segmenter": segmenter}
    if gp:
        out["geomprompt_ms"] = gp[0]["end_to_end_ms"]["median"]
        out["geomprompt_path"] = f"{gp[0]['path']} + {gp[0]['engine']}"
    if da2:
        out["da2_vitb_ms"] = da2[0]["end_to_end_ms"]["median"]
        out["da2_vitb_path"] = f"{da2[0]['path']} + {da2[0]['engine']}"
    if gp and da2:
        out["da2_over_geomprompt"] = out["da2_vitb_ms"] / out["geomprompt_ms"]
    return out


def frame_markdown(frame: dict[str, Any]) -> list[str]:
    """The whole-frame table and the roofline lines."""
    lines = [
        "",
        "Whole frame (batch 1; prompt and segmenter timed alone, then end to end):",
        "",
        "| depth from | path | segmenter (engine) | threads | prompt (ms) | segmenter (ms) | "
        "end to end (ms) | p90 (ms) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for t, block in frame["threads"].items():
        for r in block["frames"]:
            e2e = r["end_to_end_ms"]
            lines.append(
                f"| {r['depth']} | {r['path']} | {r['segmenter']} ({r['engine']}) | {t} | "
                f"{r['prompt_ms']:.1f} | {r['segmenter_ms']:.1f} | {e2e['median']:.1f} | "
                f"{e2e['p90']:.1f} |"
            )
    for t, roof in frame["roofline"].items():
        peaks = ", ".join(f"{v:.1f} GMAC/s {k}" for k, v in roof["peak_gmacs"].items())
        parts = [
            f"{k} {v['achieved_gmacs']:.1f} GMAC/s = {100 * v['fraction_of_peak']:.1f}% of "
            f"{v['peak']}"
            for k, v in roof["paths"].items()
        ]
        lines.append(
            f"\nRoofline, {t} thread(s): measured matrix-multiply peaks {peaks}; achieved "
            "(multiply-adds with attention / median latency): " + "; ".join(parts) + "."
        )
        ceiling = roof.get("ceiling")
        if ceiling:
            lines.append(
                f"Ceiling, {t} thread(s): eager fp32 GeomPrompt runs "
                f"{ceiling['eager_fp32_gmacs']:.1f} GMAC/s; the best peak ({ceiling['peak']}) "
                f"allows at most {ceiling['max_speedup']:.2f}x over it for any path that does "
                "the same multiply-adds."
            )
    return lines

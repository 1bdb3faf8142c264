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
* the roofline of each thread count (:mod:`~geomprompt.benchmark.roofline`).

Graphs (OpenVINO's DA2 paths and segmenter engine, the prompt's graph paths) are
:class:`~geomprompt.export.runner.GraphRunner` s, compiled again for each thread count.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geomprompt.benchmark.fast import with_threads
from geomprompt.benchmark.roofline import measure_peaks, roofline
from geomprompt.benchmark.timing import latency_stats, time_interleaved
from geomprompt.export.runner import GraphRunner

__all__ = ["frame_markdown", "frame_summary", "run_frame_bench"]

#: The DA2 paths tried for its fastest path (timing only: random weights).
DA2_PATHS: tuple[str, ...] = ("eager_fp32", "openvino_fp32", "openvino_int8")


def _da2_path(name: str, model: nn.Module, x: Tensor) -> Callable[[Tensor], Tensor]:
    """DA2 as ``fn(pixels (1,3,h,w)) -> (1,h,w)`` inverse depth by ``name`` (OpenVINO converts
    the PyTorch model directly: timing only)."""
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

    return GraphRunner(om, "openvino")  # static: compiled now


def _da2_to_prompt(inv: Tensor, hw: tuple[int, int]) -> Tensor:
    """DA2 inverse depth ``(1,h,w)`` -> the segmenter's depth input ``(1,3,H,W)``: resized,
    inverted and min-max scaled to 0..255 as the da2 depth source does, then normalised."""
    from geomprompt.models.depth_space import normalise_depth

    x = F.interpolate(inv.float()[:, None], size=hw, mode="bilinear", align_corners=True)
    x = (x - x.amin()) / (x.amax() - x.amin()).clamp_min(1e-6)
    depth = 1.0 / x.clamp_min(0.01)
    depth = (depth - depth.amin()) / (depth.amax() - depth.amin()).clamp_min(1e-6)
    return normalise_depth(depth * 255.0)


def _segmenter_engines(seg: nn.Module, rgb: Tensor, seed: int) -> dict[str, Callable[..., Tensor]]:
    """``{"torch": fn, "openvino": fn}``: ``fn(rgb (1,3,H,W), prompt (1,3,H,W)) -> logits``, fp32."""
    from geomprompt import runtime
    from geomprompt.export import openvino as gov
    from geomprompt.export.onnx import SegmentOnnxModel
    from geomprompt.models.segmenter import FrozenSegmenter

    frozen = seg if isinstance(seg, FrozenSegmenter) else FrozenSegmenter(seg)
    frozen = frozen.eval()

    def eager(x: Tensor, prompt: Tensor) -> Tensor:
        torch.manual_seed(runtime.eval_seed(seed))
        return frozen(x, prompt=prompt)

    wrapper = SegmentOnnxModel(None, frozen, seed=runtime.eval_seed(seed))
    om = gov.to_openvino(wrapper, tuple(rgb.shape[-2:]))
    shapes = {"rgb": tuple(rgb.shape), "prompt": tuple(rgb.shape)}
    return {"torch": eager, "openvino": GraphRunner(om, "openvino", shapes=shapes)}


@dataclass
class _Engines:
    """What the whole frame times, at one thread count: GeomPrompt's paths ``{path: fn(rgb)}``,
    each segmenter's engines ``{key: {engine: fn(rgb, prompt)}}`` and DA2's paths
    ``{path: fn(pixels)}``."""

    prompt: dict[str, Callable[..., Tensor]]
    segmenters: dict[str, dict[str, Callable[..., Tensor]]]
    da2: dict[str, Callable[..., Tensor]]

    def at(self, threads: int) -> _Engines:
        """The same engines with every graph compiled for ``threads``."""
        return _Engines(
            {n: with_threads(f, threads) for n, f in self.prompt.items()},
            {
                k: {e: with_threads(f, threads) for e, f in eng.items()}
                for k, eng in self.segmenters.items()
            },  # fmt: skip
            {n: with_threads(f, threads) for n, f in self.da2.items()},
        )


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
        ``{"threads": {t: {"stages", "frames", "da2_fastest"}}, "roofline": {t: ...}}``.
    """
    say = progress or (lambda _msg: None)
    saved = torch.get_num_threads()
    say("building the segmenters' OpenVINO graphs and DA2's paths")
    engines = _Engines(
        dict(prompt_paths), {k: _segmenter_engines(m, rgb, seed) for k, m in segmenters.items()}, {}
    )
    for name in DA2_PATHS if da2 is not None else ():
        try:
            engines.da2[name] = _da2_path(name, da2[0], da2[1])
        except Exception as err:  # a path this machine cannot run
            say(f"DA2 {name} unavailable: {type(err).__name__}: {str(err)[:120]}")
    pixels = da2[1] if da2 is not None else None
    out: dict[str, Any] = {"threads": {}, "roofline": {}}
    for t in thread_counts:
        say(f"whole frame at {t} thread(s)")
        torch.set_num_threads(t)
        try:
            at = engines.at(t)
            stages = _time_stages(at, rgb, pixels, runs, warmup, say)
            frames, da2_fast = _time_end_to_end(at, stages, rgb, pixels, runs, warmup, say)
        finally:
            torch.set_num_threads(saved)
        out["threads"][str(t)] = {"stages": stages, "frames": frames, "da2_fastest": da2_fast}
        out["roofline"][str(t)] = roofline(stages, macs, measure_peaks(t))
    return out


def _time_stages(
    engines: _Engines,
    rgb: Tensor,
    pixels: Tensor | None,
    runs: int,
    warmup: int,
    say: Callable[[str], None],
) -> dict[str, dict[str, Any]]:
    """Each stage alone: ``{"<model>:<path or engine>": {"latency_ms": stats}}``; the
    segmenters get eager fp32's prompt."""
    with torch.inference_mode():
        prompt0 = engines.prompt["eager_fp32"](rgb).float()
    fns: dict[str, Callable[[], Any]] = {}
    for n, fn in engines.prompt.items():
        fns[f"geomprompt:{n}"] = lambda fn=fn: fn(rgb)
    for n, fn in engines.da2.items():
        fns[f"da2_vitb:{n}"] = lambda fn=fn: fn(pixels)
    for k, eng in engines.segmenters.items():
        for e, fn in eng.items():
            fns[f"{k}:{e}"] = lambda fn=fn: fn(rgb, prompt0)
    times = time_interleaved(fns, runs, warmup, torch.device("cpu"), progress=say)
    return {k: {"latency_ms": latency_stats(v)} for k, v in times.items()}


def _time_end_to_end(
    engines: _Engines,
    stages: dict[str, dict[str, Any]],
    rgb: Tensor,
    pixels: Tensor | None,
    runs: int,
    warmup: int,
    say: Callable[[str], None],
) -> tuple[list[dict[str, Any]], str | None]:
    """Depth and segmenter end to end, per segmenter: GeomPrompt (eager fp32, its fastest path)
    and DA2 (eager fp32, its fastest path), eager with torch, fast with the segmenter's fastest
    engine. Returns the frame rows and DA2's fastest path."""
    hw = tuple(rgb.shape[-2:])

    def med(key: str) -> float:
        return stages[key]["latency_ms"]["median"]

    fast_prompt = next((n for n in engines.prompt if n != "eager_fp32"), "eager_fp32")
    da2_fast = min(engines.da2, key=lambda n: med(f"da2_vitb:{n}")) if engines.da2 else None
    combos: dict[str, Callable[[], Any]] = {}
    meta: dict[str, dict[str, Any]] = {}
    for k, eng in engines.segmenters.items():
        seg_fast = min(eng, key=lambda e: med(f"{k}:{e}"))
        rows = [("geomprompt", "eager_fp32", "torch"), ("geomprompt", fast_prompt, seg_fast)]
        if da2_fast is not None:
            rows += [("da2_vitb", "eager_fp32", "torch"), ("da2_vitb", da2_fast, seg_fast)]
        for depth, path, engine in rows:
            name = f"{depth}:{path}+{k}:{engine}"
            seg_fn = eng[engine]
            if depth == "geomprompt":
                p_fn = engines.prompt[path]
                combos[name] = lambda p_fn=p_fn, seg_fn=seg_fn: seg_fn(rgb, p_fn(rgb).float())
            else:
                d_fn = engines.da2[path]

                def e2e(d_fn=d_fn, seg_fn=seg_fn):
                    return seg_fn(rgb, _da2_to_prompt(d_fn(_resize(rgb, pixels)), hw))

                combos[name] = e2e
            meta[name] = {"depth": depth, "path": path, "segmenter": k, "engine": engine}
    say(f"timing {len(combos)} end-to-end frames")
    times = time_interleaved(combos, runs, warmup, torch.device("cpu"), progress=say)
    frames = [
        {
            **m,
            "prompt_ms": med(f"{m['depth']}:{m['path']}"),
            "segmenter_ms": med(f"{m['segmenter']}:{m['engine']}"),
            "end_to_end_ms": latency_stats(times[name]),
        }
        for name, m in meta.items()
    ]
    return frames, da2_fast


def _resize(rgb: Tensor, like: Tensor) -> Tensor:
    """The frame resized to DA2's input size (bicubic, as its processor)."""
    return F.interpolate(rgb, size=like.shape[-2:], mode="bicubic", align_corners=False)


def frame_summary(frame: dict[str, Any], segmenter: str = "dformer_base") -> dict[str, Any]:
    """At the most threads: GeomPrompt (its fastest path) + ``segmenter`` end to end, DA2 ViT-B
    (its fastest path) + ``segmenter``, and how many times longer DA2's frame takes."""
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

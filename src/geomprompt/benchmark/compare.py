"""Each prompt path against eager fp32: its prompt, the segmentation it leads to, and which
paths are kept.

The product rule: a path is *kept* (and may become ``geomprompt_fastest``) only when it measured
faster than eager fp32 **and** its segmentation agrees with eager fp32's on at least
:data:`KEEP_MIN_AGREEMENT` of the pixels (the trained judge's agreement when ``--judge`` is
given, else the agreement through the run's frozen segmenters). A faster path that changes the
segmentation is reported, never chosen.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch
from torch import Tensor, nn

from geomprompt.benchmark.fast import FAST_PATHS, PromptFn, build_fast_path, call_module
from geomprompt.benchmark.timing import latency_stats

__all__ = ["KEEP_MIN_AGREEMENT", "evaluate_fast_paths", "finish_fast_paths"]

#: The least segmentation agreement with eager fp32 (fraction of pixels) of a kept path.
KEEP_MIN_AGREEMENT: float = 0.99


def evaluate_fast_paths(
    module: nn.Module,
    rgb: Tensor,
    names: list[str],
    segmenters: dict[str, nn.Module],
    progress: Callable[[str], None] | None = None,
    calibration: list[list[Any]] | None = None,
) -> dict[str, tuple[PromptFn | None, dict[str, Any]]]:
    """Build each path and compare its output with eager fp32 (untimed).

    For each path: ``max_abs_prompt_diff`` (normalised prompt units) and, per frozen segmenter,
    the fraction of pixels where its argmax with the path's prompt equals the one with the fp32
    prompt (DFormer's random NMF bases re-seeded identically for both) and the max logit
    difference; ``seg_agreement`` is the lowest over the segmenters. The control
    ``control_noise_agreement`` (the fp32 prompt plus Gaussian noise of std 0.05) tells how
    strongly each segmenter reacts to prompt errors at all: with random weights DFormer ignores
    the prompt (control 100%, so its agreement says nothing) while GeminiFusion, whose depth
    branch shares the RGB weights, reacts.

    ``calibration`` goes to :func:`build_fast_path` (``openvino_int8``).

    Returns:
        ``{name: (fn or None if it failed to build, info)}``.
    """
    say = progress or (lambda _msg: None)
    if "eager_fp32" not in names:
        names = ["eager_fp32", *names]

    def segment(seg: nn.Module, prompt: Tensor) -> Tensor:
        torch.manual_seed(1234)
        return seg(rgb, prompt=prompt).float()

    out: dict[str, tuple[PromptFn | None, dict[str, Any]]] = {}
    with torch.inference_mode():
        ref = call_module(module, rgb, None).float()
        gen = torch.Generator().manual_seed(0)
        noise = torch.randn(ref.shape, generator=gen).to(ref.device) * 0.05
        refs, control = {}, {}
        for key, seg in segmenters.items():
            say(f"reference segmentation through {key}")
            refs[key] = segment(seg, ref)
            agree = segment(seg, ref + noise).argmax(1) == refs[key].argmax(1)
            control[key] = float(agree.float().mean())
        for name in names:
            info: dict[str, Any] = {"description": FAST_PATHS[name].description}
            say(f"building fast path {name}")
            try:
                threads = torch.get_num_threads()  # every engine on torch's thread count
                fn = build_fast_path(name, module, rgb, calibration=calibration, threads=threads)
                prompt = fn(rgb).float()
            except Exception as err:  # a path this machine cannot run (compiler, ORT op...)
                info["error"] = f"{type(err).__name__}: {str(err).splitlines()[0][:300]}"
                out[name] = (None, info)
                continue
            info["max_abs_prompt_diff"] = float((prompt - ref).abs().max())
            by_seg = {}
            for key, seg in segmenters.items():
                logits = segment(seg, prompt)
                by_seg[key] = {
                    "seg_agreement": float(
                        (logits.argmax(1) == refs[key].argmax(1)).float().mean()
                    ),
                    "max_abs_logit_diff": float((logits - refs[key]).abs().max()),
                    "control_noise_agreement": control[key],
                }
            info["seg_agreement"] = min(v["seg_agreement"] for v in by_seg.values())
            info["max_abs_logit_diff"] = max(v["max_abs_logit_diff"] for v in by_seg.values())
            info["by_segmenter"] = by_seg
            out[name] = (fn, info)
    return out


def finish_fast_paths(
    paths: dict[str, dict[str, Any]],
    times: dict[str, list[float]],
    min_agreement: float = KEEP_MIN_AGREEMENT,
) -> dict[str, Any] | None:
    """Add latency, speedup over eager fp32 and the keep decision to each path's info (in place):
    a path is kept when it measured faster than eager fp32 and agrees on at least
    ``min_agreement`` of the pixels (see the module docstring).

    Args:
        paths: ``{name: info}`` of :func:`evaluate_fast_paths` (after the judge, if any).
        times: ``{"fast:<name>": [ms per run]}``.
        min_agreement: the least agreement of a kept path.

    Returns:
        The ``geomprompt_fastest`` record (the fastest kept path; eager fp32 if none), or None
        when eager fp32 was not timed.
    """
    if "fast:eager_fp32" not in times:
        return None
    base = latency_stats(times["fast:eager_fp32"])["median"]
    best: tuple[float, str] | None = None
    for name, info in paths.items():
        key = f"fast:{name}"
        if key not in times:
            info["kept"] = False
            continue
        stats = latency_stats(times[key])
        info["latency_ms"] = stats
        info["speedup_vs_eager_fp32"] = base / stats["median"]
        info["faster"] = name != "eager_fp32" and stats["median"] < base
        # kept: faster and agreeing (the judged agreement when a judge replaced the random one)
        info["kept"] = info["faster"] and info.get("seg_agreement", 0.0) >= min_agreement
        if info["kept"] and (best is None or stats["median"] < best[0]):
            best = (stats["median"], name)
    name = best[1] if best else "eager_fp32"
    chosen = paths[name]
    return {
        "path": name,
        "description": chosen["description"],
        "latency_ms": chosen["latency_ms"],
        "speedup_vs_eager_fp32": chosen["speedup_vs_eager_fp32"],
        "max_abs_prompt_diff": chosen.get("max_abs_prompt_diff"),
        "seg_agreement": chosen.get("seg_agreement"),
        "rule": f"fastest path that measured faster than eager fp32 and agrees with it on >= "
        f"{min_agreement:.0%} of the pixels (eager fp32 itself if none)",
        "min_agreement": min_agreement,
    }

"""``run_bench``: GeomPrompt against the depth estimators it replaces, in one run on one device.

Reproduces the efficiency comparison of "GeomPrompt" (paper, section 4.5.1, Table 3;
authors' code kja7/geomprompt, MIT licence) and extends it: GeomPrompt, GeomPrompt-Recovery,
Depth Anything V2 ViT-S/ViT-B (``transformers``), Metric3Dv2 ViT-S (its ONNX file, when given),
and the frozen segmenters DFormer-Base and GeminiFusion MiT-B3, each at its own input size for
the same camera frame (see docs/evaluation.md, "Table 3", and docs/baselines.md):

* GeomPrompt, Recovery, DFormer: the frame zero-padded to a multiple of 32 (480x640 stays).
* Depth Anything V2: keep-ratio resize, side closest to 518, multiples of 14 (480x640 -> 518x686).
* GeminiFusion: short side 480, each side up to a multiple of 32 (530x730 -> 480x672).
* Metric3Dv2: the fixed 616x1064 canvas of its ONNX export (keep-ratio resize, padded).

Latency is batch 1 after warm-up, timed round-robin over all models (robust ratios on a shared
machine), with CUDA events and synchronisation on GPU. Weights are random unless checkpoints are
given: latency and operation counts do not depend on the weight values.
"""

from __future__ import annotations

import copy
import math
import platform
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from geomprompt.benchmark import DEFAULT_MODELS
from geomprompt.benchmark.fast import (
    cpu_bf16_support,
    evaluate_fast_paths,
    finish_fast_paths,
    latency_stats,
    list_fast_paths,
    time_interleaved,
)
from geomprompt.benchmark.flops import count_ops, peak_memory
from geomprompt.benchmark.report import checks, markdown_table, ratios

__all__ = ["DEFAULT_MODELS", "DEFAULT_SPECS", "input_sizes", "run_bench"]


_DA2_VITB: dict[str, Any] = {
    "hf_id": "depth-anything/Depth-Anything-V2-Base-hf",
    "hidden_size": 768,
    "heads": 12,
    "neck": [96, 192, 384, 768],
    "fusion": 128,
    "input_side": 518,
}

#: What each key builds; ``overrides`` in :func:`run_bench` merge into these (tests use tiny ones).
#: DA2 entries mirror the Hugging Face configs of depth-anything/Depth-Anything-V2-{Small,Base}-hf.
DEFAULT_SPECS: dict[str, dict[str, Any]] = {
    "geomprompt": {"model": "geomprompt_vits16", "kwargs": {"residual_scale": 80.0}},
    "geomprompt_recovery": {
        "model": "geomprompt_recovery_vits16",
        "kwargs": {"residual_scale": 80.0},
    },
    "da2_vits": {
        "hf_id": "depth-anything/Depth-Anything-V2-Small-hf",
        "hidden_size": 384,
        "heads": 6,
        "neck": [48, 96, 192, 384],
        "fusion": 64,
        "input_side": 518,
    },
    "da2_vitb": _DA2_VITB,
    # The same ViT-B with attention as the official Depth-Anything-V2 code runs it on a CPU (its
    # DINOv2 layers fall back from xFormers to plain softmax(q k^T) v; transformers uses SDPA).
    "da2_vitb_plain_attn": {**_DA2_VITB, "attention": "eager"},
    "metric3d_vits": {"canvas": [616, 1064]},
    "dformer_base": {"model": "dformer_base", "kwargs": {"num_classes": 37}},
    "dformerv2_base": {"model": "dformerv2_base", "kwargs": {"num_classes": 37}},
    "geminifusion_mit_b3": {
        "model": "geminifusion_mit_b3",
        "kwargs": {"num_classes": 37},
        "short_side": 480,
    },
}

#: The bench rows that are frozen segmenters (judges of the fast paths, whole-frame rows).
SEGMENTER_ROWS = ("dformer_base", "geminifusion_mit_b3", "dformerv2_base")

_LABELS = {
    "geomprompt": "GeomPrompt (ViT-S/16)",
    "geomprompt_recovery": "GeomPrompt-Recovery",
    "da2_vits": "Depth Anything V2 ViT-S",
    "da2_vitb": "Depth Anything V2 ViT-B",
    "da2_vitb_plain_attn": "Depth Anything V2 ViT-B, plain attention (official code on CPU)",
    "metric3d_vits": "Metric3Dv2 ViT-S (onnxruntime)",
    "dformer_base": "DFormer-Base (segmenter)",
    "dformerv2_base": "DFormerv2-B (segmenter, not in the paper)",
    "geminifusion_mit_b3": "GeminiFusion MiT-B3 (segmenter)",
}


def input_sizes(
    height: int,
    width: int,
    da2_side: int = 518,
    canvas: tuple[int, int] = (616, 1064),
    gf_short_side: int = 480,
) -> dict[str, tuple[int, int]]:
    """Each model's own input size for one ``height x width`` camera frame."""
    from geomprompt.baselines.depth_anything import da2_input_size
    from geomprompt.data.transforms import geminifusion_size, padded_size

    pad = padded_size(height, width, 32)
    gf = geminifusion_size(height, width, gf_short_side, 32)[1]
    da2 = da2_input_size(height, width, da2_side)
    return {
        "geomprompt": pad,
        "geomprompt_recovery": pad,
        "da2_vits": da2,
        "da2_vitb": da2,
        "da2_vitb_plain_attn": da2,
        "metric3d_vits": tuple(canvas),
        "dformer_base": pad,
        "dformerv2_base": pad,
        "geminifusion_mit_b3": gf,
    }


# ------------------------------------------------------------------------------ model builders
def _prompt_module(
    spec: dict, checkpoint: str | None, device: torch.device
) -> tuple[nn.Module, str]:
    from geomprompt.models import create_model
    from geomprompt.models.io import load_prompt_checkpoint

    if checkpoint:
        method = "recovery" if spec["model"].startswith("geomprompt_recovery") else "geomprompt"
        return load_prompt_checkpoint(checkpoint, method).module.to(device).eval(), checkpoint
    return create_model(spec["model"], **spec.get("kwargs", {})).to(device).eval(), "random"


def _da2(spec: dict, local: str | None, device: torch.device) -> tuple[nn.Module, str]:
    """Depth Anything V2 (``spec["attention"]``: transformers' attention kernel, default SDPA)."""
    model, source = _da2_model(spec, local, device)
    if spec.get("attention"):
        model.set_attn_implementation(spec["attention"])
        source += f", {spec['attention']} attention"
    return model, source


def _da2_model(spec: dict, local: str | None, device: torch.device) -> tuple[nn.Module, str]:
    """Depth Anything V2 from a local folder / the HF cache, else random weights from its config."""
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation
    from transformers.utils import logging as hf_logging

    from geomprompt.baselines.depth_anything import load_depth_anything

    for source in [local] if local else [s for s in [spec.get("hf_id")] if s]:
        try:
            return load_depth_anything(source).to(device).eval(), str(source)
        except (FileNotFoundError, OSError, ValueError):
            if local:
                raise
    hf_logging.set_verbosity_error()
    backbone = {
        "model_type": "dinov2",
        "image_size": 518,
        "hidden_size": spec["hidden_size"],
        "num_attention_heads": spec["heads"],
        "out_indices": [3, 6, 9, 12],
        "reshape_hidden_states": False,
    }
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=spec["hidden_size"],
        neck_hidden_sizes=list(spec["neck"]),
        fusion_hidden_size=spec["fusion"],
        depth_estimation_type="relative",
    )
    return DepthAnythingForDepthEstimation(config).to(device).eval(), "random (config of " + str(
        spec.get("hf_id")
    ) + ")"


def _segmenter(spec: dict, checkpoint: str | None, device: torch.device) -> tuple[nn.Module, str]:
    from geomprompt.models.official import load_segmenter

    model = load_segmenter(spec["model"], checkpoint, **({} if checkpoint else spec["kwargs"]))
    return model.to(device).eval(), checkpoint or "random"


def _onnx_params(path: str) -> int:
    import onnx
    import onnx.numpy_helper

    graph = onnx.load(path, load_external_data=False).graph
    return int(sum(math.prod(t.dims) for t in graph.initializer))


class _Entry:
    """One benchmarked model: a no-argument call, its inputs, its counts."""

    def __init__(self, key, fn, inputs, module=None, weights="random", counted=None):
        self.key, self.fn, self.inputs, self.module = key, fn, inputs, module
        self.weights, self.counted = weights, counted

    def call(self) -> Any:
        return self.fn(*self.inputs)


# ----------------------------------------------------------------------------------- run_bench
def run_bench(
    models: list[str] | tuple[str, ...] = DEFAULT_MODELS,
    size: tuple[int, int] = (480, 640),
    device: str | None = "auto",
    precision: str = "auto",
    runs: int = 20,
    warmup: int = 3,
    fast_paths: list[str] | None = None,
    compile: bool = True,
    checkpoints: dict[str, str] | None = None,
    metric3d_onnx: str | None = None,
    overrides: dict[str, dict[str, Any]] | None = None,
    seed: int = 0,
    progress: Callable[[str], None] | None = None,
    judge: str | None = None,
    calibration_frames: int = 300,
    frame_threads: list[int] | None = None,
    frame_runs: int = 5,
    router: str | None = None,
) -> dict[str, Any]:
    """Benchmark the models of :data:`DEFAULT_MODELS` (or a subset) on one device.

    Args:
        models: keys to run; ``geomprompt_fastest`` also runs every fast path of the prompt.
        size: the camera frame ``(H, W)``; each model gets its own input size for it.
        device: ``auto`` (a GPU when there is one), ``cpu``, ``cuda`` or ``cuda:N``.
        precision: ``auto`` (fp16 autocast on CUDA, as the paper's GPU table; eager fp32 on a
            CPU, the must-show), ``fp32``, ``bf16`` or ``fp16`` autocast for every PyTorch model.
        runs: timed calls per model (median and p90 reported).
        warmup: untimed calls per model first.
        fast_paths: prompt paths to try (default: all for the device, see ``fast.FAST_PATHS``).
        compile: include the ``torch.compile`` paths (each takes a minute to build on a CPU).
        checkpoints: optional weights per key: ``geomprompt`` / ``geomprompt_recovery`` (our
            checkpoints), ``dformer_base`` / ``geminifusion_mit_b3`` (official or ours),
            ``da2_vits`` / ``da2_vitb`` (local transformers folders).
        metric3d_onnx: Metric3Dv2 ViT-S ONNX file (default: ``onnx/model.onnx`` of
            onnx-community/metric3d-vit-small if it is in the local HF cache); ``metric3d_vits``
            is skipped without one.
        overrides: per-key changes merged into :data:`DEFAULT_SPECS` (tiny models in tests).
        seed: seed of the random inputs and weights.
        progress: called with short status lines.
        judge: a ``geomprompt demo --out DIR`` folder: its trained segmenter and GeomPrompt
            judge each prompt path (agreement, mIoU change; :mod:`.judge`) and pick the fastest.
        calibration_frames: judge: train frames that calibrate ``openvino_int8``.
        frame_threads: thread counts of the whole-frame table (:mod:`.frame`; default 1 and
            all); ``[]`` skips it.
        frame_runs: timed calls per callable in the whole-frame table.

    Returns:
        The JSON-ready report (``device``, ``models``, ``fast_paths``, ``ratios``, ``checks``,
        ``markdown``).
    """
    from geomprompt import runtime

    dev = runtime.resolve_device(device)
    dtype = runtime.resolve_precision(precision, dev)
    unknown = sorted(set(models) - set(DEFAULT_MODELS))
    if unknown:
        raise ValueError(f"unknown bench model(s) {unknown}; choose from {list(DEFAULT_MODELS)}")
    say = progress or (lambda _msg: None)
    checkpoints = dict(checkpoints or {})
    specs = copy.deepcopy(DEFAULT_SPECS)
    for key, change in (overrides or {}).items():
        specs[key] = {**specs[key], **change}
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    sizes = input_sizes(
        *size,
        da2_side=specs["da2_vits"]["input_side"],
        canvas=tuple(specs["metric3d_vits"]["canvas"]),
        gf_short_side=specs["geminifusion_mit_b3"]["short_side"],
    )
    wanted = list(dict.fromkeys(models))
    if "geomprompt_fastest" in wanted and "geomprompt" not in wanted:
        wanted.insert(0, "geomprompt")
    skipped: dict[str, str] = {}
    entries: dict[str, _Entry] = {}

    def rand(*shape, scale=1.0):
        return (torch.randn(shape, generator=gen) * scale).to(dev)

    for key in wanted:
        if key == "geomprompt_fastest":
            continue
        h, w = sizes[key]
        say(f"building {key} at {h}x{w}")
        if key == "geomprompt":
            m, src = _prompt_module(specs[key], checkpoints.get(key), dev)
            entries[key] = _Entry(key, m, [rand(1, 3, h, w)], m, src)
        elif key == "geomprompt_recovery":
            m, src = _prompt_module(specs[key], checkpoints.get(key), dev)
            depth = m.normalise_depth(torch.rand((1, 1, h, w), generator=gen).to(dev) * 255)
            entries[key] = _Entry(key, m, [rand(1, 3, h, w), depth], m, src)
        elif key.startswith("da2"):
            m, src = _da2(specs[key], checkpoints.get(key), dev)
            entries[key] = _Entry(
                key, lambda x, m=m: m(pixel_values=x).predicted_depth, [rand(1, 3, h, w)], m, src
            )
        elif key == "metric3d_vits":
            metric3d_onnx = metric3d_onnx or _cached_metric3d()
            if not metric3d_onnx:
                skipped[key] = "no --metric3d-onnx file given (onnx-community/metric3d-vit-small)"
                continue
            entries[key] = _metric3d_entry(metric3d_onnx, (h, w))
        else:
            m, src = _segmenter(specs[key], checkpoints.get(key), dev)
            depth = torch.rand((1, 3, h, w), generator=gen).to(dev)
            entries[key] = _Entry(key, m, [rand(1, 3, h, w), depth], m, src)

    def autocast():
        return runtime.autocast(dev, dtype)

    report_models: dict[str, dict[str, Any]] = {}
    for key, e in entries.items():
        say(f"counting {key}")
        info: dict[str, Any] = {
            "label": _LABELS[key],
            "input_hw": list(sizes[key]),
            "weights": e.weights,
        }
        if e.module is not None:
            info["params_m"] = sum(p.numel() for p in e.module.parameters()) / 1e6
            try:
                info.update(count_ops(e.fn, *e.inputs).summary())
            except Exception as err:  # a model the fake-tensor pass cannot follow
                info["flops_error"] = f"{type(err).__name__}: {str(err)[:200]}"
            with autocast():
                info.update(peak_memory(e.fn, *e.inputs, module=e.module))
        else:
            info.update(e.counted or {})
        report_models[key] = info

    timed: dict[str, Callable[[], Any]] = {}
    for key, e in entries.items():
        timed[key] = (lambda e=e: _with(autocast, e.call)) if e.module is not None else e.call
    fast_report: dict[str, dict[str, Any]] = {}
    agreement_name = None
    if "geomprompt_fastest" in wanted:
        names = fast_paths or list_fast_paths(dev.type, compile=compile)
        segs = _agreement_segmenters(specs, checkpoints, dev, entries)
        agreement_name = ", ".join(segs)
        gp = entries["geomprompt"]
        fast_fns = evaluate_fast_paths(gp.module, gp.inputs[0], names, segs, say)
        for name, (fn, info) in fast_fns.items():
            fast_report[name] = info
            if fn is not None:
                timed[f"fast:{name}"] = lambda fn=fn, x=entries["geomprompt"].inputs[0]: fn(x)
        if judge:
            from geomprompt.benchmark.judge import apply_judge

            built = [n for n, (fn, _) in fast_fns.items() if fn is not None]
            judge_info = apply_judge(judge, fast_report, built, calibration_frames, seed, say)

    say(f"timing {len(timed)} callables, {runs} rounds")
    times = time_interleaved(timed, runs, warmup, dev, progress=say)
    for key in entries:
        report_models[key]["latency_ms"] = latency_stats(times[key])
    fastest = finish_fast_paths(fast_report, times) if fast_report else None
    if fastest is not None:
        gp = report_models["geomprompt"]
        report_models["geomprompt_fastest"] = {
            "label": f"GeomPrompt, fastest path ({fastest['path']})",
            **{k: gp[k] for k in ("input_hw", "weights", "params_m") if k in gp},
            **fastest,
            **({"judge": fast_report[fastest["path"]]["judge"]} if judge else {}),
        }
    frame = None
    frame_segs = {k: entries[k].module for k in SEGMENTER_ROWS if k in entries}
    if fastest is not None and frame_segs and dev.type == "cpu" and frame_threads != []:
        from geomprompt.benchmark.frame import run_frame_bench
        from geomprompt.runtime import cpu_cores

        counts = sorted(set(frame_threads or [1, cpu_cores()]))
        prompt_paths = {"eager_fp32": fast_fns["eager_fp32"][0]}
        prompt_paths[fastest["path"]] = fast_fns[fastest["path"]][0]
        da2 = (
            (entries["da2_vitb"].module, entries["da2_vitb"].inputs[0])
            if "da2_vitb" in entries
            else None
        )
        macs = {
            k: m["macs_with_attention_g"]
            for k, m in report_models.items()
            if "macs_with_attention_g" in m
        }
        frame = run_frame_bench(
            prompt_paths,
            entries["geomprompt"].inputs[0],
            frame_segs,
            da2,
            counts,
            frame_runs,
            warmup,
            macs,
            seed,
            say,
        )

    report = {
        "device": _describe(dev),
        "device_type": dev.type,
        "torch": torch.__version__,
        "frame_hw": list(size),
        "threads": torch.get_num_threads(),
        "precision": dtype,
        "runs": runs,
        "warmup": warmup,
        "weights_note": "random weights unless a checkpoint is named: latency, MACs and memory "
        "do not depend on the weight values; prompt differences and segmentation agreement do",
        "models": report_models,
        "fast_paths": fast_report,
        "agreement_segmenter": agreement_name,
        "judge": judge_info if judge and fast_report else None,
        "frame": frame,
        "skipped": skipped,
        "health_check": None,
    }
    if "geomprompt" in entries:  # what routing (issue 20) adds per frame, next to GeomPrompt
        from geomprompt.routing.bench import health_latency

        say("timing the depth health check against GeomPrompt")
        report["health_check"] = health_latency(
            sizes["geomprompt"],
            prompt=entries["geomprompt"].module,
            router=router,
            runs=runs,
            warmup=warmup,
            device=dev,
        )
    report["ratios"] = ratios(report_models)
    if frame is not None:
        from geomprompt.benchmark.frame import frame_summary

        for key in frame_segs:
            summary = frame_summary(frame, key)
            frame.setdefault("summary", {})[key] = summary
            if "da2_over_geomprompt" in summary:
                report["ratios"][f"e2e_da2_vitb_over_geomprompt_{key}"] = summary[
                    "da2_over_geomprompt"
                ]
    report["checks"] = checks(report)
    report["markdown"] = markdown_table(report)
    return report


def _with(ctx: Callable[[], Any], fn: Callable[[], Any]) -> Any:
    with ctx():
        return fn()


def _describe(dev: torch.device) -> str:
    if dev.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(dev)}"
    flags = cpu_bf16_support()
    names = ",".join(k for k, v in flags.items() if v) or "no bf16 flags"
    cpu = platform.processor() or platform.machine()
    return f"cpu: {cpu}, {torch.get_num_threads()} threads ({names})"


def _cached_metric3d() -> str | None:
    """The fp32 ONNX file of onnx-community/metric3d-vit-small in the local HF cache, if any."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:  # pragma: no cover - ships with transformers
        return None
    path = try_to_load_from_cache("onnx-community/metric3d-vit-small", "onnx/model.onnx")
    return path if isinstance(path, str) else None


def _metric3d_entry(path: str, hw: tuple[int, int]) -> _Entry:
    from pathlib import Path

    import numpy as np

    from geomprompt.export.onnx import onnx_session

    if not Path(path).is_file():
        raise FileNotFoundError(f"--metric3d-onnx {path} does not exist")
    sess = onnx_session(path)
    inp = sess.get_inputs()[0]
    shape = [d if isinstance(d, int) else s for d, s in zip(inp.shape, (1, 3, *hw))]
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    counted = {
        "params_m": _onnx_params(path) / 1e6,
        "input_hw": list(shape[-2:]),
        "flops_note": "not counted (ONNX graph, not a PyTorch module)",
    }
    return _Entry("metric3d_vits", lambda: sess.run(None, {inp.name: x}), [], None, path, counted)


def _agreement_segmenters(specs, checkpoints, dev, entries) -> dict[str, nn.Module]:
    """The frozen segmenters that judge the fast paths' segmentation agreement: those in this
    run (DFormer-Base, GeminiFusion MiT-B3 or their ``overrides``), else DFormer-Base alone."""
    from geomprompt.models.segmenter import FrozenSegmenter

    keys = [k for k in SEGMENTER_ROWS if k in entries]
    if keys:
        return {k: FrozenSegmenter(entries[k].module).to(dev) for k in keys}
    model, _ = _segmenter(specs["dformer_base"], checkpoints.get("dformer_base"), dev)
    return {"dformer_base": FrozenSegmenter(model).to(dev)}

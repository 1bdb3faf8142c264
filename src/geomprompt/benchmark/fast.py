"""Fast inference paths for the GeomPrompt prompt modules, and the timing they are judged by.

Part of the reimplementation of "GeomPrompt" (paper, section 4.5.1 and Table 3; authors' code
kja7/geomprompt, MIT licence). The paper's efficiency claim (7.8 ms on an A40 with fp16 autocast)
is about the prompt module; these paths run the same weights faster:

* ``eager_fp32``: the reference.
* ``channels_last``: NHWC memory format for the convolutional decoder/refinement (fp32).
* ``bf16_autocast`` (CPU) / ``fp16_autocast`` (CUDA): ``torch.autocast``.
* ``bf16_weights`` (CPU) / ``fp16_weights`` (CUDA): the whole module cast to the low precision
  (no per-op casts; on CPUs with AMX/avx512_bf16 the matmuls run in bf16 hardware).
* ``compile_*``: ``torch.compile`` (inductor) of the fp32 or low-precision module.
* ``onnxruntime``: the exported graph (:mod:`geomprompt.export.onnx`) in onnxruntime, fp32.
* ``openvino_fp32`` / ``openvino_bf16`` / ``openvino_int8``: the same graph in OpenVINO
  (:mod:`geomprompt.export.openvino`), static input shape, fp32 or bf16 inference precision
  (bf16 where the CPU has it), or NNCF post-training INT8 calibrated on ``calibration`` frames.

Each path maps ImageNet-normalised RGB ``(1,3,H,W)`` to the float32 prompt ``(1,3,H,W)``; the
benchmark compares its latency, its prompt and the segmentation it leads to with eager fp32, and
keeps only the paths that measure faster.
"""

from __future__ import annotations

import copy
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from geomprompt import runtime

__all__ = [
    "FAST_PATHS",
    "FastPath",
    "build_fast_path",
    "cpu_bf16_support",
    "evaluate_fast_paths",
    "finish_fast_paths",
    "latency_stats",
    "list_fast_paths",
    "time_interleaved",
]

PromptFn = Callable[..., Tensor]


@dataclass(frozen=True)
class FastPath:
    """One way of running the prompt module.

    Attributes:
        name: key in reports.
        description: what it does.
        devices: device types where it applies.
        compiles: whether building it runs ``torch.compile`` (slow to build).
    """

    name: str
    description: str
    devices: tuple[str, ...]
    compiles: bool = False


FAST_PATHS: dict[str, FastPath] = {
    p.name: p
    for p in (
        FastPath("eager_fp32", "eager PyTorch, float32 (reference)", ("cpu", "cuda")),
        FastPath("channels_last", "eager fp32, channels-last memory format", ("cpu", "cuda")),
        FastPath("bf16_autocast", "torch.autocast bfloat16", ("cpu",)),
        FastPath("bf16_weights", "module and input cast to bfloat16", ("cpu",)),
        FastPath("fp16_autocast", "torch.autocast float16", ("cuda",)),
        FastPath("fp16_weights", "module and input cast to float16", ("cuda",)),
        FastPath("compile_fp32", "torch.compile (inductor), float32", ("cpu", "cuda"), True),
        FastPath("compile_bf16", "torch.compile of the bfloat16 module", ("cpu",), True),
        FastPath("compile_fp16", "torch.compile of the float16 module", ("cuda",), True),
        FastPath("onnxruntime", "exported ONNX graph in onnxruntime (CPU EP), float32", ("cpu",)),
        FastPath("openvino_fp32", "OpenVINO, float32 inference precision", ("cpu",)),
        FastPath("openvino_bf16", "OpenVINO, bfloat16 inference precision (AMX/avx512)", ("cpu",)),
        FastPath("openvino_int8", "OpenVINO, NNCF post-training INT8", ("cpu",)),
    )
}


def list_fast_paths(device: str, compile: bool = True) -> list[str]:
    """The paths that apply on ``device`` (``"cpu"``/``"cuda"``); ``compile=False`` drops
    the ``torch.compile`` ones."""
    return [n for n, p in FAST_PATHS.items() if device in p.devices and (compile or not p.compiles)]


def cpu_bf16_support() -> dict[str, bool]:
    """Which bf16-related instructions this CPU advertises (:func:`geomprompt.runtime.cpu_flags`)."""
    flags = runtime.cpu_flags()
    return {f: f in flags for f in ("avx512_bf16", "amx_bf16", "amx_tile", "avx512f")}


def _call(module: nn.Module, rgb: Tensor, depth: Tensor | None) -> Tensor:
    out = module(rgb) if depth is None else module(rgb, depth)
    return out[0] if isinstance(out, tuple) else out


def build_fast_path(
    name: str,
    module: nn.Module,
    example_rgb: Tensor,
    example_depth: Tensor | None = None,
    workdir: str | Path | None = None,
    calibration: list[list[Any]] | None = None,
    threads: int | None = None,
) -> PromptFn:
    """A callable ``fn(rgb[, depth_norm]) -> prompt (float32)`` running ``module`` by path
    ``name``. ``module`` is not modified (casts work on copies).

    Args:
        name: a key of :data:`FAST_PATHS`.
        module: an eval-mode GeomPrompt / GeomPrompt-Recovery module on its device.
        example_rgb: ``(1,3,H,W)`` used to export / warm up.
        example_depth: Recovery only: the normalised depth ``(1,3,H,W)`` it takes.
        workdir: where the ``onnxruntime`` path writes its graph (a temp dir if None).
        calibration: ``openvino_int8``: graph input lists (numpy, at ``example_rgb``'s size;
            default: 8 frames of the scene generator).
        threads: ``onnxruntime`` / ``openvino_*``: inference threads (None: all cores).
    """
    if name not in FAST_PATHS:
        raise ValueError(f"unknown fast path {name!r}; choose from {list(FAST_PATHS)}")
    device = example_rgb.device
    module = module.eval()

    def cast(dtype: torch.dtype) -> PromptFn:
        low = copy.deepcopy(module).to(dtype)

        def fn(rgb: Tensor, depth: Tensor | None = None) -> Tensor:
            d = depth.to(dtype) if depth is not None else None
            return _call(low, rgb.to(dtype), d).float()

        fn.module = low  # type: ignore[attr-defined]
        return fn

    if name == "eager_fp32":
        return lambda rgb, depth=None: _call(module, rgb, depth)
    if name == "channels_last":
        cl = copy.deepcopy(module).to(memory_format=torch.channels_last)
        cl_fmt = torch.channels_last
        return lambda rgb, depth=None: _call(
            cl,
            rgb.contiguous(memory_format=cl_fmt),
            None if depth is None else depth.contiguous(memory_format=cl_fmt),
        ).contiguous()
    if name in ("bf16_autocast", "fp16_autocast"):
        dtype = torch.bfloat16 if name.startswith("bf16") else torch.float16

        def auto(rgb: Tensor, depth: Tensor | None = None) -> Tensor:
            with torch.autocast(device.type, dtype=dtype):
                return _call(module, rgb, depth).float()

        return auto
    if name == "bf16_weights":
        return cast(torch.bfloat16)
    if name == "fp16_weights":
        return cast(torch.float16)
    if name.startswith("compile_"):
        dtype = {"fp32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}[name[8:]]
        base = copy.deepcopy(module).to(dtype)
        compiled = torch.compile(base, dynamic=False)

        def comp(rgb: Tensor, depth: Tensor | None = None) -> Tensor:
            d = depth.to(dtype) if depth is not None else None
            return _call(compiled, rgb.to(dtype), d).float()

        return comp
    if name.startswith("openvino_"):
        return _openvino_path(module, example_rgb, example_depth, name[9:], calibration, threads)
    return _onnxruntime_path(module, example_rgb, example_depth, workdir, threads)


def _openvino_path(
    module: nn.Module,
    example_rgb: Tensor,
    example_depth: Tensor | None,
    kind: str,
    calibration: list[list[Any]] | None,
    threads: int | None,
) -> PromptFn:
    from geomprompt.constants import DEPTH_MEAN, DEPTH_STD
    from geomprompt.export import openvino as gov
    from geomprompt.export.onnx import PromptOnnxModel

    if example_rgb.device.type != "cpu":
        raise ValueError("the OpenVINO fast paths run on the CPU only")
    hw = tuple(example_rgb.shape[-2:])
    wrapper = PromptOnnxModel(module)
    names = ["rgb", "depth"] if wrapper.is_recovery else ["rgb"]
    shape = {n: (1, 3 if n == "rgb" else 1, *hw) for n in names}
    model = gov.to_openvino(wrapper, hw)
    if kind == "int8":
        calib = calibration or gov.calibration_inputs(names, None, 8, hw)
        model = gov.quantize_int8(model, calib, shape=shape)
    precision = "bf16" if kind == "bf16" else "fp32"

    def make(n_threads: int | None) -> PromptFn:
        runner = gov.OpenVinoRunner(model, precision, n_threads, shape)

        def run(rgb: Tensor, depth: Tensor | None = None) -> Tensor:
            feed = [rgb.detach().float().numpy()]
            if depth is not None:  # the graph takes 0..255 depth (B,1,H,W)
                feed.append(((depth[:, :1].float() * DEPTH_STD + DEPTH_MEAN) * 255.0).numpy())
            return torch.from_numpy(runner(*feed))

        run.make = make  # type: ignore[attr-defined]  # the same graph at other thread counts
        run.openvino = model  # type: ignore[attr-defined]
        return run

    return make(threads)


def _onnxruntime_path(
    module: nn.Module,
    example_rgb: Tensor,
    example_depth: Tensor | None,
    workdir,
    threads: int | None = None,
) -> PromptFn:
    import tempfile

    from geomprompt.constants import DEPTH_MEAN, DEPTH_STD
    from geomprompt.export.onnx import PromptOnnxModel, export_onnx, onnx_session

    if example_rgb.device.type != "cpu":
        raise ValueError("the onnxruntime fast path runs on the CPU only")
    folder = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="gp_ort_"))
    hw = tuple(example_rgb.shape[-2:])
    path = export_onnx(PromptOnnxModel(module), folder / "prompt.onnx", example_hw=hw)

    def make(n_threads: int | None) -> PromptFn:
        session = onnx_session(path, n_threads)

        def run(rgb: Tensor, depth: Tensor | None = None) -> Tensor:
            feed = {"rgb": rgb.detach().float().numpy()}
            if depth is not None:  # the graph takes 0..255 depth (B,1,H,W)
                d = (depth[:, :1].float() * DEPTH_STD + DEPTH_MEAN) * 255.0
                feed["depth"] = d.numpy()
            return torch.from_numpy(session.run(None, feed)[0])

        run.make = make  # type: ignore[attr-defined]  # the same graph at other thread counts
        run.onnx_path = str(path)  # type: ignore[attr-defined]
        run.session = session  # type: ignore[attr-defined]
        return run

    return make(threads)


# ----------------------------------------------------------------------------------- timing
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


# ------------------------------------------------------------------------ fast-path evaluation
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
        ref = _call(module, rgb, None).float()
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
    paths: dict[str, dict[str, Any]], times: dict[str, list[float]], min_agreement: float = 0.99
) -> dict[str, Any] | None:
    """Add latency, speedup over eager fp32 and the keep decision to each path's info (in place):
    a path is kept when it measured faster than eager fp32 and agrees on at least
    ``min_agreement`` of the pixels. Return the ``geomprompt_fastest`` record (the fastest kept
    path; eager fp32 if none), or None if there is no eager reference."""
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
        "rule": f"fastest path that measured faster than eager fp32 with >= {min_agreement:.0%} "
        "segmentation agreement (eager fp32 itself if none)",
    }

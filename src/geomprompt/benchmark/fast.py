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

Each path maps ImageNet-normalised RGB ``(1,3,H,W)`` (and, for Recovery, the normalised depth
``(1,3,H,W)``) to the float32 prompt ``(1,3,H,W)``; :mod:`~geomprompt.benchmark.compare` compares
its prompt and the segmentation it leads to with eager fp32 and keeps only the paths that are
faster and agree.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from geomprompt import runtime
from geomprompt.export.runner import GraphRunner
from geomprompt.models.depth_space import prompt_to_depth

__all__ = [
    "FAST_PATHS",
    "FastPath",
    "GraphPath",
    "build_fast_path",
    "call_module",
    "cpu_bf16_support",
    "list_fast_paths",
    "with_threads",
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


def call_module(module: nn.Module, rgb: Tensor, depth: Tensor | None) -> Tensor:
    """The prompt of a prompt module: ``(1,3,H,W)[, depth_norm (1,3,H,W)] -> (1,3,H,W)``."""
    out = module(rgb) if depth is None else module(rgb, depth)
    return out[0] if isinstance(out, tuple) else out


class GraphPath:
    """A prompt path that runs an exported prompt graph: ``path(rgb[, depth_norm]) -> prompt``.

    The graph takes Recovery's depth on the 0..255 scale ``(1,1,H,W)``; the path takes it
    normalised ``(1,3,H,W)``, as the PyTorch paths do.

    Args:
        runner: the graph (inputs ``rgb`` and, for Recovery, ``depth``).
    """

    def __init__(self, runner: GraphRunner) -> None:
        self.runner = runner

    def __call__(self, rgb: Tensor, depth: Tensor | None = None) -> Tensor:
        if depth is None:
            return self.runner(rgb)
        return self.runner(rgb, prompt_to_depth(depth[:, :1].float()))

    def with_threads(self, threads: int | None) -> GraphPath:
        """The same graph at ``threads`` inference threads."""
        return GraphPath(self.runner.with_threads(threads))


def with_threads(fn: Callable[..., Tensor], threads: int | None) -> Callable[..., Tensor]:
    """``fn`` at ``threads``: a graph (:class:`GraphPath`, :class:`GraphRunner`) is compiled
    for that count; PyTorch callables follow ``torch.set_num_threads`` and come back as they are."""
    if isinstance(fn, (GraphPath, GraphRunner)):
        return fn.with_threads(threads)
    return fn


def build_fast_path(
    name: str,
    module: nn.Module,
    example_rgb: Tensor,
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
            return call_module(low, rgb.to(dtype), d).float()

        return fn

    if name == "eager_fp32":
        return lambda rgb, depth=None: call_module(module, rgb, depth)
    if name == "channels_last":
        cl = copy.deepcopy(module).to(memory_format=torch.channels_last)
        cl_fmt = torch.channels_last
        return lambda rgb, depth=None: call_module(
            cl,
            rgb.contiguous(memory_format=cl_fmt),
            None if depth is None else depth.contiguous(memory_format=cl_fmt),
        ).contiguous()
    if name in ("bf16_autocast", "fp16_autocast"):
        dtype = torch.bfloat16 if name.startswith("bf16") else torch.float16

        def auto(rgb: Tensor, depth: Tensor | None = None) -> Tensor:
            with torch.autocast(device.type, dtype=dtype):
                return call_module(module, rgb, depth).float()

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
            return call_module(compiled, rgb.to(dtype), d).float()

        return comp
    if name.startswith("openvino_"):
        return _openvino_path(module, example_rgb, name[9:], calibration, threads)
    return _onnxruntime_path(module, example_rgb, workdir, threads)


def _openvino_path(
    module: nn.Module,
    example_rgb: Tensor,
    kind: str,
    calibration: list[list[Any]] | None,
    threads: int | None,
) -> GraphPath:
    from geomprompt.export import openvino as gov
    from geomprompt.export.onnx import PromptOnnxModel

    if example_rgb.device.type != "cpu":
        raise ValueError("the OpenVINO fast paths run on the CPU only")
    hw = tuple(example_rgb.shape[-2:])
    wrapper = PromptOnnxModel(module)
    names = ["rgb", "depth"] if wrapper.is_recovery else ["rgb"]
    shapes = {n: (1, 3 if n == "rgb" else 1, *hw) for n in names}
    model = gov.to_openvino(wrapper, hw)
    if kind == "int8":
        calib = calibration or gov.calibration_inputs(names, None, 8, hw)
        model = gov.quantize_int8(model, calib, shape=shapes)
    precision = "bf16" if kind == "bf16" else "fp32"
    return GraphPath(GraphRunner(model, "openvino", precision, threads, shapes=shapes))


def _onnxruntime_path(
    module: nn.Module,
    example_rgb: Tensor,
    workdir: str | Path | None,
    threads: int | None = None,
) -> GraphPath:
    import tempfile

    from geomprompt.export.onnx import PromptOnnxModel, export_onnx

    if example_rgb.device.type != "cpu":
        raise ValueError("the onnxruntime fast path runs on the CPU only")
    folder = Path(workdir) if workdir is not None else Path(tempfile.mkdtemp(prefix="gp_ort_"))
    hw = tuple(example_rgb.shape[-2:])
    path = export_onnx(PromptOnnxModel(module), folder / "prompt.onnx", example_hw=hw)
    return GraphPath(GraphRunner(path, "onnxruntime", threads=threads))

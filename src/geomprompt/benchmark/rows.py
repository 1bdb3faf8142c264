"""The rows of ``geomprompt bench``: what each key builds, at which input size, and its inputs.

Each model gets its own input size for the same camera frame (see docs/evaluation.md,
"Table 3", and docs/baselines.md):

* GeomPrompt, Recovery, DFormer: the frame zero-padded to a multiple of 32 (480x640 stays).
* Depth Anything V2: keep-ratio resize, side closest to 518, multiples of 14 (480x640 -> 518x686).
* GeminiFusion: short side 480, each side up to a multiple of 32 (530x730 -> 480x672).
* Metric3Dv2: the fixed 616x1064 canvas of its ONNX export (keep-ratio resize, padded).

Weights are random unless checkpoints are given: latency and operation counts do not depend on
the weight values.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

__all__ = [
    "DEFAULT_SPECS",
    "LABELS",
    "SEGMENTER_ROWS",
    "Entry",
    "build_da2",
    "build_entry",
    "build_prompt",
    "build_segmenter",
    "input_sizes",
]

_DA2_VITB: dict[str, Any] = {
    "hf_id": "depth-anything/Depth-Anything-V2-Base-hf",
    "hidden_size": 768,
    "heads": 12,
    "neck": [96, 192, 384, 768],
    "fusion": 128,
    "input_side": 518,
}

#: What each key builds; ``overrides`` of :func:`~geomprompt.benchmark.bench.run_bench` merge into
#: these (tests use tiny ones).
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

LABELS = {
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
def build_prompt(spec: dict, checkpoint: str | None, device: torch.device) -> tuple[nn.Module, str]:
    from geomprompt.models import create_model
    from geomprompt.models.io import load_prompt

    if checkpoint:
        method = "recovery" if spec["model"].startswith("geomprompt_recovery") else "geomprompt"
        return load_prompt(checkpoint, method).module.to(device).eval(), checkpoint
    return create_model(spec["model"], **spec.get("kwargs", {})).to(device).eval(), "random"


def build_da2(spec: dict, local: str | None, device: torch.device) -> tuple[nn.Module, str]:
    """Depth Anything V2 (``spec["attention"]``: transformers' attention kernel, default SDPA)."""
    model, source = _da2_from(spec, local, device)
    if spec.get("attention"):
        model.set_attn_implementation(spec["attention"])
        source += f", {spec['attention']} attention"
    return model, source


def _da2_from(spec: dict, local: str | None, device: torch.device) -> tuple[nn.Module, str]:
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


def build_segmenter(
    spec: dict, checkpoint: str | None, device: torch.device
) -> tuple[nn.Module, str]:
    from geomprompt.models.official import load_segmenter_model

    model = load_segmenter_model(
        spec["model"], checkpoint, **({} if checkpoint else spec["kwargs"])
    )
    return model.to(device).eval(), checkpoint or "random"


def _onnx_params(path: str) -> int:
    import onnx
    import onnx.numpy_helper

    graph = onnx.load(path, load_external_data=False).graph
    return int(sum(math.prod(t.dims) for t in graph.initializer))


class Entry:
    """One benchmarked model: a no-argument call, its inputs, its counts."""

    def __init__(
        self,
        key: str,
        fn: Callable[..., Any],
        inputs: list[Any],
        module: nn.Module | None = None,
        weights: str = "random",
        counted: dict[str, Any] | None = None,
    ) -> None:
        self.key, self.fn, self.inputs, self.module = key, fn, inputs, module
        self.weights, self.counted = weights, counted

    def call(self) -> Any:
        return self.fn(*self.inputs)


def cached_metric3d() -> str | None:
    """The fp32 ONNX file of onnx-community/metric3d-vit-small in the local HF cache, if any."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:  # pragma: no cover - ships with transformers
        return None
    path = try_to_load_from_cache("onnx-community/metric3d-vit-small", "onnx/model.onnx")
    return path if isinstance(path, str) else None


def metric3d_entry(path: str, hw: tuple[int, int]) -> Entry:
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
    return Entry("metric3d_vits", lambda: sess.run(None, {inp.name: x}), [], None, path, counted)


def build_entry(
    key: str,
    spec: dict[str, Any],
    hw: tuple[int, int],
    checkpoint: str | None,
    device: torch.device,
    gen: torch.Generator,
    metric3d_onnx: str | None = None,
) -> Entry | str:
    """Row ``key`` built from ``spec`` at input size ``hw``, with random inputs drawn from
    ``gen`` (``(1,3,h,w)`` RGB; Recovery: + 8-bit depth normalised; segmenters: + a depth
    ``(1,3,h,w)`` in ``[0, 1)``), or why it is skipped."""
    h, w = hw

    def rand(*shape: int) -> torch.Tensor:
        return torch.randn(shape, generator=gen).to(device)

    if key == "geomprompt":
        m, src = build_prompt(spec, checkpoint, device)
        return Entry(key, m, [rand(1, 3, h, w)], m, src)
    if key == "geomprompt_recovery":
        m, src = build_prompt(spec, checkpoint, device)
        depth = m.normalise_depth(torch.rand((1, 1, h, w), generator=gen).to(device) * 255)
        return Entry(key, m, [rand(1, 3, h, w), depth], m, src)
    if key.startswith("da2"):
        m, src = build_da2(spec, checkpoint, device)
        return Entry(
            key, lambda x, m=m: m(pixel_values=x).predicted_depth, [rand(1, 3, h, w)], m, src
        )
    if key == "metric3d_vits":
        path = metric3d_onnx or cached_metric3d()
        if not path:
            return "no --metric3d-onnx file given (onnx-community/metric3d-vit-small)"
        return metric3d_entry(path, hw)
    m, src = build_segmenter(spec, checkpoint, device)
    depth = torch.rand((1, 3, h, w), generator=gen).to(device)
    return Entry(key, m, [rand(1, 3, h, w), depth], m, src)

"""OpenVINO graphs of GeomPrompt (alone or with its frozen segmenter), and NNCF INT8 quantisation.

Deployment on Intel CPUs for the method of "GeomPrompt" (authors' code kja7/geomprompt, MIT
licence) with the frozen DFormer (VCIP-RGBD/DFormer, MIT) / GeminiFusion (JiaDingCN/GeminiFusion,
MIT) segmenters, through OpenVINO (openvinotoolkit/openvino, Apache-2.0) and its post-training
quantiser NNCF (openvinotoolkit/nncf, Apache-2.0).

Source graph: the ONNX graph of :mod:`geomprompt.export.onnx` (its tracing-friendly wrappers,
dynamic B/H/W, verified against eager), read by ``openvino.convert_model``. Measured with
torch 2.14 / OpenVINO 2026.5 on GeomPrompt ViT-S/16 at 480x640: from ONNX the graph matches
eager to 3e-7 and keeps the fused ``ScaledDotProductAttention``; converting the PyTorch model
directly (``convert_model(module, example_input=...)``) gives 2.5e-4 (timm's antialiased bicubic
position-embedding resize) and needs the same wrappers to be faithful, in 20 s instead of 1 s.

Precisions (at run time: :class:`~geomprompt.export.runner.GraphRunner`):

* ``fp32``: ``INFERENCE_PRECISION_HINT=f32`` (set explicitly: on CPUs with AMX or avx512_bf16
  OpenVINO otherwise runs bf16 by default).
* ``bf16``: the same graph with ``INFERENCE_PRECISION_HINT=bf16``, only where the CPU reports
  ``BF16`` among its optimisation capabilities (a clear error elsewhere).
* INT8: :func:`quantize_int8`, NNCF post-training quantisation (``ModelType.TRANSFORMER``, fused
  attention left in floating point so OpenVINO keeps its attention kernel) calibrated on frames of
  the user's data or of the scene generator; with a validation function and ``max_drop``, NNCF's
  accuracy-aware variant returns layers to floating point until the metric drops by at most
  ``max_drop``.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = [
    "calibration_inputs",
    "onnx_to_openvino",
    "quantize_int8",
    "read_openvino",
    "save_openvino",
    "to_openvino",
    "verify_openvino",
]


def _ov():
    from geomprompt.extras import require

    return require("openvino", "the OpenVINO backend")


def onnx_to_openvino(path: str | os.PathLike):
    """An ``openvino.Model`` from an ONNX file (dynamic axes stay dynamic)."""
    return _ov().convert_model(str(path))


def to_openvino(wrapper: nn.Module, example_hw: tuple[int, int] = (480, 640), opset: int = 17):
    """A :class:`~geomprompt.export.onnx.PromptOnnxModel` or ``SegmentOnnxModel`` as an
    ``openvino.Model`` (through its ONNX graph, written to a temporary folder); dynamic B/H/W."""
    from geomprompt.export.onnx import export_onnx

    with tempfile.TemporaryDirectory(prefix="gp_ov_") as tmp:
        path = export_onnx(wrapper, Path(tmp) / "graph.onnx", example_hw=example_hw, opset=opset)
        model = onnx_to_openvino(path)
        # convert_model reads the file lazily for large constants: materialise before cleanup
        return model.clone()


def save_openvino(model: Any, path: str | os.PathLike) -> Path:
    """Write ``model`` as ``<path>.xml`` + ``.bin`` (weights kept in fp32; both files replaced
    only once fully written)."""
    ov = _ov()
    xml = Path(path).with_suffix(".xml")
    xml.parent.mkdir(parents=True, exist_ok=True)
    tmp = xml.with_name(f".{xml.stem}.tmp.xml")
    ov.save_model(model, str(tmp), compress_to_fp16=False)
    os.replace(tmp.with_suffix(".bin"), xml.with_suffix(".bin"))
    os.replace(tmp, xml)
    return xml


def read_openvino(path: str | os.PathLike):
    """An ``openvino.Model`` from an ``.xml`` IR (or an ``.onnx`` file)."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(
            f"{p} does not exist: write one with geomprompt export --format openvino"
        )
    return _ov().Core().read_model(str(p))


# ------------------------------------------------------------------------------ calibration
def _frames(
    data: str | os.PathLike | None, count: int, hw: tuple[int, int], seed: int, start: int = 0
):
    """``count`` ``(rgb uint8 (H,W,3), depth uint8 (H,W))`` pairs at ``hw`` from frame ``start``
    on: the train split of dataset ``data`` (SUN RGB-D layout, cycled if shorter), else the
    scene generator's."""
    import cv2

    h, w = hw
    if data is not None:
        from geomprompt.data.dataset import RGBDDataset

        ds = RGBDDataset(data, "train")
        for i in range(start, start + count):
            s = ds.load(i % len(ds))
            rgb = cv2.resize(s["rgb"], (w, h), interpolation=cv2.INTER_LINEAR)
            depth = cv2.resize(s["depth_u8"], (w, h), interpolation=cv2.INTER_NEAREST)
            yield rgb, depth
        return
    from geomprompt.data.synth import depth_to_uint8, render_item

    for i in range(start, start + count):
        frame = render_item(seed, "train", i, (h, w))
        yield frame.rgb, depth_to_uint8(frame.depth)


def calibration_inputs(
    input_names: Sequence[str],
    data: str | os.PathLike | None = None,
    count: int = 300,
    hw: tuple[int, int] = (480, 640),
    seed: int = 0,
    prompt_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    start: int = 0,
) -> list[list[np.ndarray]]:
    """Graph inputs for calibration: one list of arrays per frame, in ``input_names`` order.

    ``rgb (1,3,H,W)`` ImageNet-normalised, ``depth (1,1,H,W)`` on the 0..255 scale, ``prompt``
    (a segmenter-alone graph) from ``prompt_fn(rgb)``, else the frame's depth normalised with
    DFormer's depth statistics (what a prompt imitates).

    Args:
        input_names: the graph's inputs (``rgb``, ``depth``, ``prompt``; ``nmf_bases`` cannot be
            calibrated: export with fixed bases).
        data: a dataset folder (its train split); None: frames of the scene generator.
        count: number of frames.
        hw: frame size (multiples of 32).
        seed: the generator's seed.
        prompt_fn: ``(1,3,H,W) -> (1,3,H,W)`` prompt for ``prompt`` inputs.
        start: index of the first frame (held-out validation frames start after calibration's).
    """
    from geomprompt.data.transforms import normalize_rgb
    from geomprompt.models.depth_space import normalise_depth

    if "nmf_bases" in input_names:
        raise ValueError("a graph with an nmf_bases input cannot be quantised: use fixed bases")
    out = []
    for rgb_u8, depth_u8 in _frames(data, count, hw, seed, start):
        rgb = normalize_rgb(rgb_u8)[None].numpy()
        depth = depth_u8.astype(np.float32)[None, None]
        feed = {"rgb": rgb, "depth": depth}
        if "prompt" in input_names:
            if prompt_fn is not None:
                feed["prompt"] = prompt_fn(rgb)
            else:
                feed["prompt"] = normalise_depth(torch.from_numpy(depth)).numpy()
        out.append([feed[n] for n in input_names])
    return out


def quantize_int8(
    model: Any,
    calibration: Sequence[Sequence[np.ndarray]],
    validation: Sequence[Sequence[np.ndarray]] | None = None,
    metric: Callable[[Any, Sequence[Sequence[np.ndarray]]], float] | None = None,
    max_drop: float | None = None,
    shape: dict[str, Sequence[int]] | None = None,
) -> Any:
    """NNCF post-training INT8 quantisation of an ``openvino.Model``.

    Args:
        model: the fp32 graph (not modified).
        calibration: input lists (:func:`calibration_inputs`); all are used.
        validation: accuracy-aware mode: the inputs ``metric`` is computed on.
        metric: ``metric(compiled_model, validation) -> float`` (higher is better), e.g. the
            argmax agreement with the fp32 graph.
        max_drop: accuracy-aware mode: the largest absolute drop of ``metric`` accepted.
        shape: reshape to static shapes first, e.g. ``{"rgb": (1, 3, 480, 640)}``.

    Returns:
        The quantised ``openvino.Model``.
    """
    import logging

    import nncf

    logging.getLogger("nncf").setLevel(logging.ERROR)
    model = model.clone()
    if shape:
        model.reshape({k: list(v) for k, v in shape.items()})
    names = [i.get_any_name() for i in model.inputs]

    def feed(item: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
        return dict(zip(names, item))

    data = nncf.Dataset(list(calibration), feed)
    settings: dict[str, Any] = {
        "model_type": nncf.ModelType.TRANSFORMER,
        "subset_size": len(calibration),
        "fast_bias_correction": True,
        # fused attention stays floating point: OpenVINO keeps its attention kernel
        "ignored_scope": nncf.IgnoredScope(types=["ScaledDotProductAttention"], validate=False),
    }
    if max_drop is None:
        return nncf.quantize(model, data, **settings)
    if validation is None or metric is None:
        raise ValueError(
            "accuracy-aware quantisation (max_drop) needs validation inputs and a metric"
        )
    return nncf.quantize_with_accuracy_control(
        model,
        data,
        nncf.Dataset(list(validation), feed),
        validation_fn=metric,
        max_drop=max_drop,
        drop_type=nncf.DropType.ABSOLUTE,
        **settings,
    )


# ----------------------------------------------------------------------------- verification
def verify_openvino(
    model: Any,
    wrapper: nn.Module,
    inputs: Sequence[Sequence[np.ndarray]],
    precision: str = "fp32",
    atol: float = 1e-4,
    rtol: float = 1e-4,
    min_agreement: float | None = None,
) -> dict[str, Any]:
    """The graph in OpenVINO against the wrapper in eager PyTorch on the same inputs.

    With ``min_agreement`` None (an fp32 graph): passes when every
    ``max|ov - eager| <= atol + rtol * max|eager|``. With ``min_agreement`` (an INT8 graph of
    prompt + segmenter): passes when the argmax agrees on at least that fraction of the pixels;
    the differences are reported. A prompt-only INT8 graph is reported, not judged.

    Returns:
        ``{"passed", "rule", "checks": [{"hw", "max_abs_diff", "bound", "ok"[,
        "argmax_agreement"]}]}``.
    """
    import torch

    from geomprompt.export.runner import GraphRunner

    runner = GraphRunner(model, "openvino", precision)
    logits = getattr(wrapper, "segmenter", None) is not None
    checks = []
    for item in inputs:
        with torch.no_grad():
            ref = wrapper.eval()(*[torch.from_numpy(a) for a in item]).float().numpy()
        out = runner.run(dict(zip(runner.input_names, item)))
        if out.shape != ref.shape:
            raise ValueError(f"OpenVINO output {out.shape} but eager {ref.shape}")
        diff = float(np.abs(out - ref).max())
        bound = atol + rtol * float(np.abs(ref).max())
        check: dict[str, Any] = {"hw": list(item[0].shape[-2:]), "max_abs_diff": diff}
        check["bound"] = bound
        if logits:
            check["argmax_agreement"] = float((out.argmax(1) == ref.argmax(1)).mean())
        if min_agreement is None:
            check["ok"] = diff <= bound
        else:
            check["ok"] = check.get("argmax_agreement", 1.0) >= min_agreement
        checks.append(check)
    if min_agreement is None:
        rule = "max|openvino - eager| <= atol + rtol * max|eager|"
    elif logits:
        rule = f"argmax agreement with eager fp32 >= {min_agreement:.1%}"
    else:
        rule = "INT8 prompt graph: differences reported, not judged (add --segmenter to judge)"
    return {"passed": all(c["ok"] for c in checks), "rule": rule, "checks": checks}

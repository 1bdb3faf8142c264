"""``geomprompt export --format openvino``: the fp32 or NNCF INT8 OpenVINO IR, verified.

The graph is the ONNX graph of :mod:`geomprompt.export.onnx` read by OpenVINO (see
:mod:`geomprompt.export.openvino`). It takes the place of ``<out>.xml`` only once OpenVINO agrees
with eager PyTorch: fp32 within ``atol + rtol * max|eager|`` on random inputs at two sizes; INT8
(with a segmenter) on at least 99% of the pixels of held-out calibration-like frames. A graph that
fails is kept as ``<out stem>.failed.xml``.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from torch import nn

from geomprompt.export.config import ExportConfig
from geomprompt.export.runner import GraphRunner

__all__ = ["INT8_MIN_AGREEMENT", "export_openvino"]

#: An INT8 graph with its segmenter must give eager fp32's argmax on this fraction of pixels.
INT8_MIN_AGREEMENT: float = 0.99


def _agreement_metric(reference: GraphRunner) -> Callable[[Any, Any], float]:
    """NNCF validation function: mean argmax agreement of a compiled graph with ``reference``
    (the fp32 graph) over the validation items (input lists in the graph's input order)."""
    cache: dict[int, np.ndarray] = {}

    def metric(compiled: Any, items: Any) -> float:
        values = []
        for item in items:
            key = id(item[0])
            if key not in cache:
                cache[key] = reference.run(dict(zip(reference.input_names, item))).argmax(1)
            out = np.asarray(compiled(list(item))[0])
            values.append(float((out.argmax(1) == cache[key]).mean()))
        return float(np.mean(values))

    return metric


def _move(staged: Path, target: Path) -> Path:
    os.replace(staged.with_suffix(".bin"), target.with_suffix(".bin"))
    os.replace(staged, target)
    return target


def export_openvino(
    cfg: ExportConfig,
    wrapper: nn.Module,
    target: Path,
    hw: tuple[int, int],
    say: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Write ``target`` (``.xml`` + ``.bin``) for ``cfg`` (``--quantize``, ``--calibration-*``,
    ``--max-drop``), verify it unless ``cfg.verify`` is off, write ``<out>.config.yaml``.

    Returns:
        ``{"path", "config", "inputs", "quantize", "verification"}``.
    """
    from geomprompt.config import write_config
    from geomprompt.export import onnx as gx
    from geomprompt.export import openvino as gov

    names = gx._input_names(wrapper)
    say(f"converting to OpenVINO through the ONNX graph (traced at {hw[0]}x{hw[1]})")
    model = gov.to_openvino(wrapper, hw, opset=cfg.opset)
    held_out: list[list[np.ndarray]] = []
    if cfg.quantize == "int8":
        source = cfg.calibration_data or "the scene generator"
        say(f"calibrating INT8 on {cfg.calibration_frames} frames of {source} at {hw[0]}x{hw[1]}")
        calib = gov.calibration_inputs(names, cfg.calibration_data, cfg.calibration_frames, hw)
        n_val = min(50, max(4, cfg.calibration_frames // 6))
        held_out = gov.calibration_inputs(
            names, cfg.calibration_data, n_val, hw, start=cfg.calibration_frames
        )
        if cfg.max_drop is not None:
            metric = _agreement_metric(GraphRunner(model, "openvino"))
            model = gov.quantize_int8(model, calib, held_out, metric, cfg.max_drop)
        else:
            model = gov.quantize_int8(model, calib)
    staged = gov.save_openvino(model, target.with_name(f"{target.stem}.unverified.xml"))
    failed = target.with_name(f"{target.stem}.failed.xml")
    report: dict[str, Any] = {"inputs": names, "quantize": cfg.quantize, "verification": None}
    if not cfg.verify:
        path = _move(staged, target)
    else:
        if cfg.quantize == "int8":
            inputs = held_out[:8]
            result = gov.verify_openvino(staged, wrapper, inputs, min_agreement=INT8_MIN_AGREEMENT)
        else:
            atol = gx.ATOL if cfg.atol is None else cfg.atol
            rtol = gx.RTOL if cfg.rtol is None else cfg.rtol
            sizes = [hw, (hw[0] + 32, hw[1] + 64)]
            inputs = [
                [t.numpy() for t in gx._example_inputs(wrapper, s, 1, 17 * k + 1)]
                for k, s in enumerate(sizes)
            ]
            result = gov.verify_openvino(staged, wrapper, inputs, atol=atol, rtol=rtol)
        report["verification"] = result
        path = _move(staged, target if result["passed"] else failed)
        say(f"OpenVINO vs eager: {result['rule']}")
        for c in result["checks"]:
            extra = (
                f", argmax agreement {c['argmax_agreement']:.4%}" if "argmax_agreement" in c else ""
            )
            say(
                f"  {c['hw'][0]}x{c['hw'][1]}: max |diff| {c['max_abs_diff']:.3g} (bound "
                f"{c['bound']:.3g}){extra}: {'ok' if c['ok'] else 'FAILED'}"
            )
        if not result["passed"]:
            say(f"verification FAILED: the graph is kept as {failed}; {target} was not written")
    report["path"] = str(path)
    report["config"] = str(write_config(cfg, path.with_suffix(".config.yaml")))
    if path == target:
        say(f"wrote {path} and {path.with_suffix('.bin')} (inputs {', '.join(names)})")
    return report

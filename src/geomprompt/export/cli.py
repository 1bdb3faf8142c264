"""``geomprompt export``: ONNX / OpenVINO graphs of the prompt modules (with or without the
segmenter).

    geomprompt export --prompt-checkpoint runs/gp --segmenter dformer_base \
        --segmenter-checkpoint SUNRGBD_DFormer_Base.pth --out geomprompt_dformer.onnx

Flags come from :class:`~geomprompt.export.config.ExportConfig`; the resolved config is written
beside the graph as ``<out>.config.yaml``. (``geomprompt predict`` lives in
:mod:`geomprompt.predict.cli`.)
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from geomprompt.config import add_config_arguments, config_from_args
from geomprompt.export.config import ExportConfig

__all__ = ["COMMANDS", "run_export"]


def _prompt_of(cfg: ExportConfig):
    """The prompt checkpoint of ``cfg``, loaded and checked: a GeomPrompt module from
    ``--prompt-checkpoint`` or a GeomPrompt-Recovery one from ``--recovery-checkpoint``."""
    from geomprompt.models.io import load_prompt

    if (cfg.prompt_checkpoint is None) == (cfg.recovery_checkpoint is None):
        raise ValueError(
            "pass exactly one of --prompt-checkpoint (a GeomPrompt module) or "
            "--recovery-checkpoint (a GeomPrompt-Recovery module)"
        )
    if cfg.recovery_checkpoint is not None:
        return load_prompt(cfg.recovery_checkpoint, "recovery", cfg.segmenter)
    return load_prompt(cfg.prompt_checkpoint, "geomprompt", cfg.segmenter)


def _check_calibration_data(cfg: ExportConfig) -> None:
    """``--calibration-data`` is used by an INT8 OpenVINO export only, and is a dataset with a
    train split: both checked before the conversion."""
    if cfg.calibration_data is None:
        return
    if cfg.format != "openvino" or cfg.quantize != "int8":
        raise ValueError(
            "--calibration-data is read by --format openvino --quantize int8 only: drop it, or "
            "add those flags"
        )
    from geomprompt.data import RGBDDataset

    try:
        RGBDDataset(cfg.calibration_data, "train")
    except ValueError as err:
        raise ValueError(f"--calibration-data {cfg.calibration_data}: {err}") from None


def _require_backend(cfg: ExportConfig) -> None:
    """The packages ``cfg`` needs, before any work: onnx (its graph is checked with it),
    onnxruntime (verification), openvino and, for INT8, nncf."""
    from geomprompt.extras import require

    require("onnx", "geomprompt export")
    if cfg.format == "openvino":
        require("openvino", "geomprompt export --format openvino")
        if cfg.quantize == "int8":
            require("nncf", "geomprompt export --quantize int8")
    elif cfg.verify:
        require("onnxruntime", "verifying the exported graph (--no-verify skips it)")


def run_export(
    cfg: ExportConfig, say: Callable[[str], None] = print, force: bool = False
) -> dict[str, Any]:
    """Export the graph of ``cfg``, write ``<out>.config.yaml`` and (unless ``verify`` is off)
    check the graph against eager PyTorch in onnxruntime.

    An existing ``out`` is replaced only with ``force``. A graph that fails verification does
    not take the place of ``out``: it is kept as ``<out stem>.failed.onnx`` (with its
    ``.failed.config.yaml``) for inspection, and the report's ``path`` names it.

    DFormer's fixed NMF bases are drawn after ``torch.manual_seed(runtime.eval_seed(seed))``,
    the bases :class:`~geomprompt.predict.Pipeline` and evaluation use with the same ``seed``.

    Returns:
        ``{"path", "config", "inputs", "verification"}`` (``verification`` is ``None`` when
        skipped; else :func:`~geomprompt.export.onnx.verify_onnx`'s report).
    """
    from geomprompt import checks, runtime
    from geomprompt.config import check_config, write_config
    from geomprompt.export import onnx as gx
    from geomprompt.utils import parse_hw

    check_config(cfg)
    _require_backend(cfg)
    hw = parse_hw(cfg.example_size)
    checks.output_file("--out", cfg.out, "geomprompt.onnx")
    if (cfg.segmenter is None) != (cfg.segmenter_checkpoint is None):
        raise ValueError("pass --segmenter and --segmenter-checkpoint together (or neither)")
    if cfg.segmenter_checkpoint is not None and not Path(cfg.segmenter_checkpoint).exists():
        raise FileNotFoundError(f"--segmenter-checkpoint {cfg.segmenter_checkpoint} does not exist")
    checks.checkpoints_in_use(cfg, "export")
    _check_calibration_data(cfg)
    ckpt = _prompt_of(cfg)
    suffix = ".xml" if cfg.format == "openvino" else ".onnx"
    target = Path(str(cfg.out)).with_suffix(suffix)
    from geomprompt.outputs import claim

    beside = [".config.yaml"] + ([".bin"] if cfg.format == "openvino" else [])
    claim([target, *(target.with_suffix(s) for s in beside)], force)
    if cfg.segmenter:
        from geomprompt.models.official import load_segmenter_model
        from geomprompt.models.segmenter import FrozenSegmenter

        seg = FrozenSegmenter(load_segmenter_model(cfg.segmenter, cfg.segmenter_checkpoint))
        bases_seed = runtime.eval_seed(cfg.seed)
        wrapper = gx.SegmentOnnxModel(ckpt.module, seg, nmf_bases=cfg.nmf_bases, seed=bases_seed)
    else:
        wrapper = gx.PromptOnnxModel(ckpt.module)
    names = gx._input_names(wrapper)
    if cfg.format == "openvino":
        from geomprompt.export.openvino_cli import export_openvino

        return export_openvino(cfg, wrapper, target, hw, say)
    if not cfg.verify:
        path = gx.export_onnx(wrapper, target, example_hw=hw, opset=cfg.opset, dynamo=cfg.dynamo)
        config_path = write_config(cfg, target.with_suffix(".config.yaml"))
        say(f"wrote {path} (inputs {', '.join(names)}; dynamic batch, height and width)")
        return {
            "path": str(path),
            "config": str(config_path),
            "inputs": names,
            "verification": None,
        }
    # The graph takes the place of ``target`` only once onnxruntime agrees with eager.
    staged = target.with_name(f"{target.stem}.unverified.onnx")
    failed = target.with_name(f"{target.stem}.failed.onnx")
    staged = gx.export_onnx(wrapper, staged, example_hw=hw, opset=cfg.opset, dynamo=cfg.dynamo)
    atol = gx.ATOL if cfg.atol is None else cfg.atol
    rtol = gx.RTOL if cfg.rtol is None else cfg.rtol
    sizes = [hw, (hw[0] + 32, hw[1] + 64)]
    try:
        result = gx.verify_onnx(staged, wrapper, sizes, atol=atol, rtol=rtol)
    except Exception:
        os.replace(staged, failed)
        say(f"verification could not run: the graph is kept as {failed}; {target} was not written")
        raise
    path = target if result["passed"] else failed
    os.replace(staged, path)
    config_path = write_config(cfg, path.with_suffix(".config.yaml"))
    if result["passed"]:
        say(f"wrote {path} (inputs {', '.join(names)}; dynamic batch, height and width)")
    report: dict[str, Any] = {
        "path": str(path),
        "config": str(config_path),
        "inputs": names,
        "verification": result,
    }
    say(f"onnxruntime vs eager on random inputs: {result['rule']} (atol={atol:g}, rtol={rtol:g})")
    for c in result["checks"]:
        extra = f", argmax agreement {c['argmax_agreement']:.4%}" if "argmax_agreement" in c else ""
        say(
            f"  {c['hw'][0]}x{c['hw'][1]}: max |diff| {c['max_abs_diff']:.3g} <= {c['bound']:.3g}: "
            f"{'ok' if c['ok'] else 'FAILED'}{extra}"
        )
    if isinstance(wrapper, gx.SegmentOnnxModel) and wrapper.nmf:
        spread = gx.nmf_bases_spread(wrapper, hw)
        say(
            f"  (DFormer's own per-call NMF redraw moves the logits by up to "
            f"{spread['max_abs_diff']:.3g}, argmax agreement {spread['argmax_agreement']:.2%}; "
            f"the graph uses {cfg.nmf_bases} bases)"
        )
    if not result["passed"]:
        kept = "left as it was" if target.exists() else "not written"
        say(
            f"verification FAILED: the graph is kept as {failed} for inspection and {target} "
            f"was {kept}; raise --atol/--rtol if the differences above are acceptable"
        )
    return report


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, ExportConfig)
    p.add_argument("--force", action="store_true", help="replace an existing --out graph")


def _run(args: argparse.Namespace) -> int:
    report = run_export(config_from_args(args, ExportConfig), force=args.force)
    verification = report["verification"]
    if verification is not None and not verification["passed"]:
        print(f"verification FAILED: graph kept as {report['path']}", file=sys.stderr)
        return 1
    return 0


COMMANDS = {
    "export": (
        "export GeomPrompt (optionally with its segmenter) to ONNX or OpenVINO",
        _add,
        _run,
    ),
}

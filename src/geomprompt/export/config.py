"""The config of ``geomprompt export``: its flags, its YAML keys and ``<out>.config.yaml``."""

from __future__ import annotations

from dataclasses import dataclass

from geomprompt.config import (
    option,
    out_field,
    prompt_checkpoint_field,
    recovery_checkpoint_field,
    seed_field,
    segmenter_checkpoint_field,
    segmenter_field,
)

__all__ = ["ExportConfig"]


@dataclass
class ExportConfig:
    """``geomprompt export``: GeomPrompt or GeomPrompt-Recovery (optionally with its frozen
    segmenter) as one ONNX graph verified in onnxruntime, or one OpenVINO IR (fp32 or NNCF INT8)
    verified in OpenVINO, against eager PyTorch."""

    prompt_checkpoint: str | None = prompt_checkpoint_field(
        help="GeomPrompt checkpoint to export (or --recovery-checkpoint; exactly one)"
    )
    recovery_checkpoint: str | None = recovery_checkpoint_field(
        help="GeomPrompt-Recovery checkpoint to export (or --prompt-checkpoint; exactly one)"
    )
    segmenter: str | None = segmenter_field(
        help="also put this frozen segmenter into the graph (a registered name, e.g. dformer_base)"
    )
    segmenter_checkpoint: str | None = segmenter_checkpoint_field(
        help="the segmenter's weights (official .pth, one of ours or a run folder)"
    )
    out: str | None = out_field(
        "output .onnx file, or .xml for --format openvino (the resolved config goes beside it "
        "as <out>.config.yaml)"
    )
    format: str = option(
        "onnx",
        "onnx (verified in onnxruntime) or openvino (.xml + .bin IR, verified in OpenVINO)",
        choices=("onnx", "openvino"),
    )
    quantize: str = option(
        "none",
        "openvino: int8 = NNCF post-training INT8 quantisation, calibrated on --calibration-data",
        choices=("none", "int8"),
    )
    calibration_data: str | None = option(
        None, "int8: dataset folder whose train frames calibrate (none: the scene generator's)"
    )
    calibration_frames: int = option(300, "int8: frames used to calibrate")
    max_drop: float | None = option(
        None,
        "int8 with --segmenter: accuracy-aware quantisation, layers go back to fp32 until the "
        "argmax agreement with fp32 drops by at most this (e.g. 0.005)",
    )
    example_size: str = option("480x640", "tracing size HxW (multiples of 32)")
    opset: int = option(17, "ONNX opset")
    nmf_bases: str = option(
        "fixed",
        "DFormer's random NMF bases: a fixed seeded tensor in the graph, or a graph input",
        choices=("fixed", "input"),
    )
    seed: int = seed_field(
        "DFormer's fixed NMF bases: torch seed 12345 + seed, the bases predict and eval draw "
        "(0: the authors')"
    )
    atol: float | None = option(None, "verification absolute tolerance (none: 1e-4)")
    rtol: float | None = option(None, "verification relative tolerance (none: 1e-4)")
    verify: bool = option(True, "check the graph against eager in onnxruntime")
    dynamo: bool = option(False, "use the torch.export-based exporter")

    def check(self) -> None:
        """Ranges of the settings (see :func:`geomprompt.config.check_config`)."""
        from geomprompt import checks as c

        c.at_least(self, 0, "atol", "rtol", "seed", "max_drop")
        c.at_least(self, 1, "calibration_frames")
        if self.quantize != "none" and self.format != "openvino":
            raise ValueError(f"--quantize {self.quantize} needs --format openvino")
        if self.quantize == "int8" and self.nmf_bases == "input":
            raise ValueError(
                "--quantize int8 calibrates fixed inputs: use --nmf-bases fixed (the default)"
            )
        if self.max_drop is not None and (self.quantize != "int8" or self.segmenter is None):
            raise ValueError(
                "--max-drop (accuracy-aware INT8) needs --quantize int8 and --segmenter: the "
                "accuracy is the segmentation's argmax agreement with the fp32 graph"
            )
        h, w = c.hw(self, "example_size")
        if h % 32 or w % 32:
            raise ValueError(
                f"--example-size {self.example_size}: both sides must be multiples of 32"
            )
        low, high = opset_range()
        if not low <= self.opset <= high:
            raise ValueError(
                f"--opset {self.opset}: expected {low}..{high} (the opsets this torch exports; "
                f"the ViT's attention needs {MIN_OPSET} or later), e.g. --opset 17"
            )


#: The first opset with the ViT's ``scaled_dot_product_attention`` in torch's exporter.
MIN_OPSET = 14


def opset_range() -> tuple[int, int]:
    """``(lowest, highest)`` ``--opset`` the graph can be exported with by this torch."""
    try:
        from torch.onnx._constants import ONNX_MAX_OPSET
    except ImportError:  # a torch without the table: the range known to work
        ONNX_MAX_OPSET = 20
    return MIN_OPSET, int(ONNX_MAX_OPSET)

"""Metric3Dv2 (ViT-S) as a depth source, from its ONNX export through onnxruntime.

A baseline of "GeomPrompt" (paper, section 4.3, Table 1 "Metric3Dv2"; see docs/baselines.md).
Metric3D (github.com/YvanYin/Metric3D, BSD-2-Clause) has no PyPI
package and its torch.hub code needs mmcv and CUDA, so the ONNX export is used
(``onnx-community/metric3d-vit-small`` on Hugging Face: ``onnx/model.onnx`` fp32 or
``onnx/model_fp16.onnx``; or the file written by Metric3D's own ``onnx/metric3d_onnx_export.py``).

Pre-processing as Metric3D's ONNX demo: keep-ratio resize (bilinear) into 616x1064, padded
symmetrically with the mean colour (123.675, 116.28, 103.53); the intrinsics scale alike. The
model predicts depth for a canonical camera with focal length 1000; metric depth is
``pred * fx_scaled / 1000``, clipped to [0, 300] m. The 8-bit depth is min-max per image (near = 0)
like the dataset's depth, so the focal length cancels there.

The input convention is read from the graph: an input named ``pixel_values`` takes
ImageNet-normalised values, any other name (``image`` in Metric3D's export) takes 0..255 RGB and
normalises inside the graph. ``input_format`` overrides it.
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from geomprompt.baselines.handcrafted import minmax_to_u8

__all__ = ["METRIC3D_HF_ID", "METRIC3D_INPUT_SIZE", "Metric3DOnnx", "find_metric3d_onnx"]

METRIC3D_HF_ID = "onnx-community/metric3d-vit-small"
METRIC3D_INPUT_SIZE: tuple[int, int] = (616, 1064)
#: The mean colour (0..255, RGB) used for padding and normalisation.
_MEAN = np.array([123.675, 116.28, 103.53], np.float32)
_STD = np.array([58.395, 57.12, 57.375], np.float32)
#: Default focal length in pixels (the Kinect v1 camera of NYU / most SUN RGB-D images).
DEFAULT_FOCAL = 518.8579
_CANONICAL_FOCAL = 1000.0
_MAX_DEPTH = 300.0


def _missing(where: str) -> FileNotFoundError:
    return FileNotFoundError(
        f"Metric3Dv2 ViT-S ONNX file not found ({where}). Nothing is downloaded. On a machine with "
        f"network: `huggingface-cli download {METRIC3D_HF_ID} onnx/model.onnx` (fp32; "
        "onnx/model_fp16.onnx is the fp16 export), then pass the file with --depth-model "
        "/path/to/model.onnx or copy the Hugging Face cache here. Licences: the ONNX export is "
        "CC0-1.0 (onnx-community); Metric3D's code and weights are BSD-2-Clause "
        "(github.com/YvanYin/Metric3D)."
    )


def find_metric3d_onnx(path: str | os.PathLike | None = None) -> Path:
    """The ONNX file to use: ``path`` (a file, or a folder holding ``onnx/model.onnx`` or
    ``model.onnx``), else the local Hugging Face cache; a clear error when there is none."""
    if path is not None:
        p = Path(path).expanduser()
        for candidate in (p, p / "onnx" / "model.onnx", p / "model.onnx"):
            if candidate.is_file():
                return candidate
        raise _missing(f"looked for {p}")
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:  # pragma: no cover - installed with transformers
        raise _missing("no --depth-model given and huggingface_hub is unavailable") from None
    for filename in ("onnx/model.onnx", "onnx/model_fp16.onnx"):
        cached = try_to_load_from_cache(METRIC3D_HF_ID, filename)
        if isinstance(cached, str):
            return Path(cached)
    raise _missing(f"no --depth-model given and {METRIC3D_HF_ID} is not in the Hugging Face cache")


class Metric3DOnnx:
    """Metric3Dv2 through onnxruntime.

    Args:
        path: the ONNX file (or a folder / ``None`` for the cache, see :func:`find_metric3d_onnx`).
        device: ``"cuda"`` uses onnxruntime's CUDA provider when installed, else the CPU.
        focal: focal length ``fx`` in pixels of the original image (:data:`DEFAULT_FOCAL`).
        input_size: network input ``(H, W)``; a graph with fixed spatial dimensions sets it.
        input_format: ``"auto"``, ``"raw"`` (0..255 RGB) or ``"normalized"`` (ImageNet mean/std).
    """

    def __init__(
        self,
        path: str | os.PathLike | None = None,
        device: str = "cpu",
        focal: float = DEFAULT_FOCAL,
        input_size: tuple[int, int] = METRIC3D_INPUT_SIZE,
        input_format: str = "auto",
    ) -> None:
        from geomprompt.extras import require

        ort = require("onnxruntime", "Metric3Dv2 (its ONNX release runs in onnxruntime)")
        self.path = find_metric3d_onnx(path)
        providers = ["CPUExecutionProvider"]
        if str(device).startswith("cuda") and "CUDAExecutionProvider" in (
            ort.get_available_providers()
        ):
            providers.insert(0, "CUDAExecutionProvider")
        options = ort.SessionOptions()
        options.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(str(self.path), options, providers=providers)
        except Exception as err:  # onnxruntime raises its own exception types
            raise ValueError(f"cannot load {self.path} as an ONNX model: {err}") from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            names = [i.name for i in inputs]
            raise ValueError(f"{self.path}: expected one image input, the graph has {names}")
        self.input_name = inputs[0].name
        shape = list(inputs[0].shape)
        if len(shape) == 4 and all(isinstance(v, int) for v in shape[2:]):
            input_size = (int(shape[2]), int(shape[3]))
        self.input_size = (int(input_size[0]), int(input_size[1]))
        if input_format == "auto":
            input_format = "normalized" if self.input_name == "pixel_values" else "raw"
        if input_format not in ("raw", "normalized"):
            raise ValueError(f"input_format must be auto, raw or normalized, got {input_format!r}")
        self.input_format = input_format
        self.focal = float(focal)

    def _prepare(self, rgb: np.ndarray) -> tuple[np.ndarray, tuple[int, int, int, int], float]:
        h, w = rgb.shape[:2]
        th, tw = self.input_size
        scale = min(th / h, tw / w)
        nh, nw = max(1, int(h * scale)), max(1, int(w * scale))
        x = cv2.resize(rgb.astype(np.float32), (nw, nh), interpolation=cv2.INTER_LINEAR)
        ph, pw = th - nh, tw - nw
        pad = (ph // 2, ph - ph // 2, pw // 2, pw - pw // 2)
        x = cv2.copyMakeBorder(x, *pad, cv2.BORDER_CONSTANT, value=_MEAN.tolist())
        if self.input_format == "normalized":
            x = (x - _MEAN) / _STD
        return np.ascontiguousarray(x.transpose(2, 0, 1)[None], np.float32), pad, scale

    def predict_metric(self, rgb: np.ndarray, focal: float | None = None) -> np.ndarray:
        """Metric depth in metres at the image size: ``(H,W,3) uint8 -> (H,W) float32``."""
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValueError(f"expected an RGB image (H,W,3), got shape {rgb.shape}")
        x, (top, bottom, left, right), scale = self._prepare(rgb)
        out = np.asarray(self.session.run(None, {self.input_name: x})[0], np.float32)
        out = out.reshape(out.shape[-2:])
        th, tw = self.input_size
        if out.shape != (th, tw):
            out = cv2.resize(out, (tw, th), interpolation=cv2.INTER_LINEAR)
        out = out[top : th - bottom, left : tw - right]
        h, w = rgb.shape[:2]
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_LINEAR)
        fx_scaled = (self.focal if focal is None else float(focal)) * scale
        return np.clip(out * fx_scaled / _CANONICAL_FOCAL, 0.0, _MAX_DEPTH).astype(np.float32)

    def depth_u8(self, rgb: np.ndarray, focal: float | None = None) -> np.ndarray:
        """8-bit depth, near = 0, min-max per image: ``(H,W,3) uint8 -> (H,W) uint8``."""
        return minmax_to_u8(self.predict_metric(rgb, focal))

    def describe(self) -> dict[str, str]:
        return {
            "model": str(self.path),
            "input": f"{self.input_name} ({self.input_format}) {self.input_size}",
            "licence_note": "ONNX export CC0-1.0; Metric3D BSD-2-Clause",
        }

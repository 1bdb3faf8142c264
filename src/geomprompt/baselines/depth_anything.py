"""Depth Anything V2 as a depth source for the frozen segmenter (a baseline of the paper).

Used by "GeomPrompt" (paper, section 4.3, Table 1: "DA2" and "DA2 [Hypersim]"; see
docs/baselines.md). The model runs through Hugging Face ``transformers``
(``AutoModelForDepthEstimation``), loaded from a local folder or the local Hugging Face cache only;
nothing is downloaded.

Pre-processing follows the original Depth Anything V2 inference: RGB in [0, 1], bicubic resize
keeping the aspect ratio so that the side whose scale is closest to 1 becomes ``input_size``
(518) and both sides are multiples of 14, ImageNet mean/std. The prediction is resized back
bilinearly (align_corners=True). Relative models predict inverse depth (larger = nearer), which
is inverted (reciprocal) first; metric models predict metres. Either is then min-max normalised
per image to the dataset's 8-bit convention (near = 0, far = 255).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from geomprompt.baselines.handcrafted import minmax_to_u8
from geomprompt.constants import IMAGENET_MEAN, IMAGENET_STD

__all__ = [
    "DA2_MODELS",
    "DepthAnythingV2",
    "da2_input_size",
    "inverse_to_depth",
    "load_depth_anything",
]

#: Depth-source name -> (default Hugging Face model id, licence of its weights).
DA2_MODELS: dict[str, tuple[str, str]] = {
    "da2": ("depth-anything/Depth-Anything-V2-Base-hf", "CC-BY-NC-4.0"),
    "da2-metric-indoor": ("depth-anything/Depth-Anything-V2-Metric-Indoor-Base-hf", "CC-BY-NC-4.0"),
}
_LICENCES = (
    "licences: Depth-Anything-V2-Small(-hf) and Metric-*-Small are Apache-2.0; the Base and Large "
    "weights are CC-BY-NC-4.0 (non-commercial)"
)


def da2_input_size(height: int, width: int, size: int = 518, multiple: int = 14) -> tuple[int, int]:
    """The network input size for an ``height x width`` image (keep-ratio, multiples of 14).

    The scale whose deviation from 1 is smaller is used for both sides, each side then rounded to
    the nearest multiple of ``multiple`` (e.g. 480x640 -> 518x686).
    """
    sh, sw = size / height, size / width
    scale = sw if abs(1 - sw) < abs(1 - sh) else sh

    def fit(v: float) -> int:
        return max(multiple, int(round(v / multiple)) * multiple)

    return fit(scale * height), fit(scale * width)


def inverse_to_depth(inverse: np.ndarray, floor: float = 0.01) -> np.ndarray:
    """Relative inverse depth -> relative depth: ``1 / max(x, floor * max(x))``, ``(H,W)``.

    The floor bounds the far range to ``1/floor`` times the nearest depth (sky, zero disparity).
    """
    x = np.asarray(inverse, dtype=np.float64)
    top = float(np.nanmax(x)) if x.size else 0.0
    if not np.isfinite(top) or top <= 0:
        return np.zeros_like(x)
    return 1.0 / np.maximum(x, floor * top)


def _missing(model: str, name: str, err: Exception | None) -> FileNotFoundError:
    default_id = DA2_MODELS.get(name, DA2_MODELS["da2"])[0]
    why = f" ({type(err).__name__}: {str(err).splitlines()[0]})" if err else ""
    return FileNotFoundError(
        f"Depth Anything V2 model {model!r} is not available locally{why}. Nothing is downloaded. "
        f"Pass --depth-model with a local folder holding config.json + model.safetensors, or put "
        f"the model in the Hugging Face cache on a machine with network: "
        f"`huggingface-cli download {default_id}` (then copy ~/.cache/huggingface). Model ids: "
        "depth-anything/Depth-Anything-V2-{Small,Base,Large}-hf (relative, 'da2'; the paper uses "
        "Base) and depth-anything/Depth-Anything-V2-Metric-Indoor-{Small,Base,Large}-hf (metric, "
        f"Hypersim, 'da2-metric-indoor'); {_LICENCES}."
    )


def load_depth_anything(model: str | os.PathLike | None, name: str = "da2"):
    """Load a ``transformers`` depth model from a folder or the local HF cache (offline).

    Args:
        model: local folder, or a Hugging Face id already in the cache; ``None`` = the default id
            of ``name`` (:data:`DA2_MODELS`).
        name: ``"da2"`` or ``"da2-metric-indoor"`` (sets the default id and the error message).
    """
    from geomprompt.extras import require

    require("transformers", f"--depth-source {name} (Depth Anything V2)")
    from transformers import AutoModelForDepthEstimation
    from transformers.utils import logging as hf_logging

    model = str(model) if model is not None else DA2_MODELS.get(name, DA2_MODELS["da2"])[0]
    path = Path(model).expanduser()
    if path.exists() or model.startswith((".", "/", "~")) or model.count("/") > 1:
        if not (path / "config.json").is_file():
            raise _missing(model, name, None)
        model = str(path)
    hf_logging.disable_progress_bar()
    try:
        return AutoModelForDepthEstimation.from_pretrained(model, local_files_only=True).eval()
    except (OSError, ValueError) as err:
        raise _missing(model, name, err) from None


class DepthAnythingV2:
    """Depth Anything V2 producing the dataset's 8-bit depth convention.

    Args:
        model: a ``transformers`` depth model, a local folder or a cached HF id (see
            :func:`load_depth_anything`).
        name: ``"da2"`` (relative) or ``"da2-metric-indoor"`` (metric); only used for defaults.
        kind: ``"relative"`` or ``"metric"``; ``None`` reads ``config.depth_estimation_type``.
        device: where the model runs.
        input_size: the target side of the keep-ratio resize (518 in Depth Anything V2).
        fp16: autocast to float16 on CUDA.
    """

    def __init__(
        self,
        model=None,
        name: str = "da2",
        kind: str | None = None,
        device: str | torch.device = "cpu",
        input_size: int = 518,
        fp16: bool = True,
    ) -> None:
        if model is None or isinstance(model, str | os.PathLike):
            source = str(model) if model is not None else DA2_MODELS.get(name, DA2_MODELS["da2"])[0]
            model = load_depth_anything(model, name)
        else:
            source = getattr(getattr(model, "config", None), "_name_or_path", type(model).__name__)
        self.model = model.to(device).eval()
        self.source = source
        self.device = torch.device(device)
        cfg_kind = getattr(getattr(model, "config", None), "depth_estimation_type", "relative")
        self.kind = kind or cfg_kind or "relative"
        if self.kind not in ("relative", "metric"):
            raise ValueError(f"kind must be 'relative' or 'metric', got {self.kind!r}")
        self.input_size = int(input_size)
        self.fp16 = fp16

    def _pixels(self, rgb: np.ndarray) -> torch.Tensor:
        h, w = rgb.shape[:2]
        nh, nw = da2_input_size(h, w, self.input_size)
        x = cv2.resize(rgb.astype(np.float32) / 255.0, (nw, nh), interpolation=cv2.INTER_CUBIC)
        x = (x - np.array(IMAGENET_MEAN, np.float32)) / np.array(IMAGENET_STD, np.float32)
        return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))[None].to(self.device)

    @torch.no_grad()
    def predict(self, rgb: np.ndarray) -> np.ndarray:
        """The model's raw output at the image size: ``(H,W,3) uint8 -> (H,W) float32``
        (inverse depth for relative models, metres for metric ones)."""
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"expected an RGB uint8 image (H,W,3), got {rgb.dtype} {rgb.shape}")
        pixels = self._pixels(rgb)
        amp = self.fp16 and self.device.type == "cuda"
        with torch.autocast("cuda", dtype=torch.float16, enabled=amp):
            out = self.model(pixel_values=pixels).predicted_depth
        out = out.float().reshape(1, 1, *out.shape[-2:])
        out = F.interpolate(out, size=rgb.shape[:2], mode="bilinear", align_corners=True)
        return out[0, 0].cpu().numpy()

    def depth_u8(self, rgb: np.ndarray) -> np.ndarray:
        """8-bit depth, near = 0, min-max per image: ``(H,W,3) uint8 -> (H,W) uint8``."""
        raw = self.predict(rgb)
        depth = inverse_to_depth(raw) if self.kind == "relative" else raw
        return minmax_to_u8(depth)

    def describe(self) -> dict[str, str]:
        return {"model": self.source, "kind": self.kind, "licence_note": _LICENCES}

"""Joint RGB / depth / label transforms for training and for each evaluation protocol.

Training (the authors' GeomPrompt recipe, paper section 4.1, docs/recipe.md; kja7/geomprompt, MIT
licence; DFormer's padding convention, VCIP-RGBD/DFormer, MIT licence): random horizontal flip,
random scale from a fixed list (RGB bilinear, depth and label nearest), random crop, then
padding to the crop size centred (RGB with 0 in normalised space, depth with 0, label with 255).

Evaluation, for the paper "GeomPrompt": ``"dformer"``, ``"authors"`` and ``"single"`` keep the
stored resolution (the multi-scale and padding logic lives in the evaluator);
``"geminifusion"`` reproduces GeminiFusion's ``Resize`` (JiaDingCN/GeminiFusion, MIT licence):
short side to 480 (rounded), then each side up to a multiple of 32, as two successive
resizes (530x730 -> 480x661 -> 480x672); RGB and depth bilinear, labels nearest.

All transforms take and return the sample dicts of :class:`~geomprompt.data.RGBDDataset`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from geomprompt.constants import EVAL_PROTOCOLS, IGNORE_INDEX, IMAGENET_MEAN, IMAGENET_STD

_MEAN = np.asarray(IMAGENET_MEAN, np.float32) * 255
_INV_STD = 1.0 / (np.asarray(IMAGENET_STD, np.float32) * 255)

TRAIN_SCALES: tuple[float, ...] = (0.5, 0.75, 1.0, 1.25, 1.5, 1.75)


def normalize_rgb(rgb: np.ndarray) -> torch.Tensor:
    """ImageNet normalisation: ``(H, W, 3)`` uint8 RGB -> ``(3, H, W)`` float32."""
    x = (rgb.astype(np.float32) - _MEAN) * _INV_STD
    return torch.from_numpy(np.ascontiguousarray(x.transpose(2, 0, 1)))


def to_tensors(sample: dict[str, Any]) -> dict[str, Any]:
    """Raw numpy sample -> tensors at the stored size (``rgb``, ``depth``, ``depth_u8``,
    ``label``; ``index`` and ``name`` are kept)."""
    out = dict(sample)
    depth_u8 = np.ascontiguousarray(sample["depth_u8"])
    out["rgb"] = normalize_rgb(sample["rgb"])
    out["depth_u8"] = torch.from_numpy(depth_u8)
    out["depth"] = out["depth_u8"].float().unsqueeze(0)
    out["label"] = torch.from_numpy(np.ascontiguousarray(sample["label"], dtype=np.int64))
    return out


def padded_size(h: int, w: int, multiple: int = 32) -> tuple[int, int]:
    """``(h, w)`` rounded up to multiples of ``multiple``: ``padded_size(50, 70) == (64, 96)``."""
    return -(-int(h) // multiple) * multiple, -(-int(w) // multiple) * multiple


def pad_to_multiple(x: torch.Tensor, multiple: int = 32, value: float = 0.0) -> torch.Tensor:
    """Pad the last two dims at the bottom and right up to multiples of ``multiple``.

    The one padding of the package (the segmenters' 1/32 stride): ``(..., H, W) -> (..., H', W')``
    with ``(H', W') = padded_size(H, W, multiple)``, constant ``value`` (0: RGB in normalised
    space, depth on the 0..255 scale). ``x`` itself is returned when no padding is needed; crop
    results back with ``[..., :H, :W]``.
    """
    h, w = x.shape[-2:]
    ph, pw = (-h) % multiple, (-w) % multiple
    return F.pad(x, (0, pw, 0, ph), value=value) if ph or pw else x


def _pad_centre(x: torch.Tensor, h: int, w: int, value: float) -> torch.Tensor:
    """Pad the last two dims to ``(h, w)``, split as DFormer does (extra pixel bottom/right)."""
    dh, dw = max(0, h - x.shape[-2]), max(0, w - x.shape[-1])
    if dh == 0 and dw == 0:
        return x
    pad = (dw // 2, dw - dw // 2, dh // 2, dh - dh // 2)
    if x.dim() == 2:
        return F.pad(x[None], pad, value=value)[0]
    return F.pad(x, pad, value=value)


class TrainTransform:
    """Random flip, random scale and random crop/pad to ``crop``.

    The randomness comes from ``rng`` when given, else from
    ``numpy.random.default_rng((seed, epoch, index))``, so the augmentation of a sample depends
    only on (seed, epoch, index) whatever the worker or batch order. Draw order: flip, scale,
    crop row, crop column.

    Args:
        crop: output ``(H, W)``.
        scales: scale factors to choose from uniformly.
        flip: random horizontal flip with probability 0.5.
        seed: base seed.
    """

    def __init__(
        self,
        crop: tuple[int, int] = (480, 480),
        scales: Sequence[float] = TRAIN_SCALES,
        flip: bool = True,
        seed: int = 0,
    ) -> None:
        if len(crop) != 2 or min(crop) < 1:
            raise ValueError(f"crop must be (height, width) with positive sides, got {crop!r}")
        if not scales or min(scales) <= 0:
            raise ValueError(f"scales must be positive numbers, got {scales!r}")
        self.crop = (int(crop[0]), int(crop[1]))
        self.scales = tuple(float(s) for s in scales)
        self.flip = flip
        self.seed = int(seed)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def rng_for(self, index: int) -> np.random.Generator:
        return np.random.default_rng((self.seed, self.epoch, int(index)))

    def __call__(
        self, sample: dict[str, Any], rng: np.random.Generator | None = None
    ) -> dict[str, Any]:
        rng = rng if rng is not None else self.rng_for(sample["index"])
        rgb, depth, label = sample["rgb"], sample["depth_u8"], sample["label"]
        if self.flip and rng.random() < 0.5:
            rgb, depth, label = rgb[:, ::-1], depth[:, ::-1], label[:, ::-1]
        s = self.scales[int(rng.integers(len(self.scales)))]
        h, w = label.shape
        sh, sw = max(1, round(h * s)), max(1, round(w * s))
        if (sh, sw) != (h, w):
            rgb = cv2.resize(np.ascontiguousarray(rgb), (sw, sh), interpolation=cv2.INTER_LINEAR)
            depth = cv2.resize(
                np.ascontiguousarray(depth), (sw, sh), interpolation=cv2.INTER_NEAREST
            )
            label = cv2.resize(
                np.ascontiguousarray(label.astype(np.uint8)),
                (sw, sh),
                interpolation=cv2.INTER_NEAREST,
            )
        ch, cw = self.crop
        top = int(rng.integers(0, sh - ch + 1)) if sh > ch else 0
        left = int(rng.integers(0, sw - cw + 1)) if sw > cw else 0
        win = (slice(top, top + ch), slice(left, left + cw))
        out = to_tensors({**sample, "rgb": rgb[win], "depth_u8": depth[win], "label": label[win]})
        out["rgb"] = _pad_centre(out["rgb"], ch, cw, 0.0)
        out["depth_u8"] = _pad_centre(out["depth_u8"], ch, cw, 0)
        out["depth"] = _pad_centre(out["depth"], ch, cw, 0.0)
        out["label"] = _pad_centre(out["label"], ch, cw, IGNORE_INDEX)
        return out

    def __repr__(self) -> str:
        return (
            f"TrainTransform(crop={self.crop}, scales={self.scales}, flip={self.flip}, "
            f"seed={self.seed})"
        )


def geminifusion_size(h: int, w: int, short_side: int = 480, multiple: int = 32):
    """GeminiFusion's two evaluation sizes: (short side -> ``short_side``, then up to
    ``multiple``). ``geminifusion_size(530, 730) == ((480, 661), (480, 672))``."""
    s = short_side / min(h, w)
    nh, nw = round(h * s), round(w * s)
    return (nh, nw), (math.ceil(nh / multiple) * multiple, math.ceil(nw / multiple) * multiple)


class EvalTransform:
    """Deterministic evaluation preprocessing for one protocol.

    Args:
        protocol: ``"dformer"``, ``"authors"``, ``"single"`` (stored size) or
            ``"geminifusion"`` (resize, see the module docstring).
        short_side: GeminiFusion's target short side (480; smaller for tiny tests).
        multiple: GeminiFusion's size multiple (32).
        antialias: antialias the bilinear downscale; GeminiFusion ran on tensors without it.
    """

    def __init__(
        self,
        protocol: str = "dformer",
        short_side: int = 480,
        multiple: int = 32,
        antialias: bool = False,
    ) -> None:
        if protocol not in EVAL_PROTOCOLS:
            raise ValueError(f"protocol must be one of {EVAL_PROTOCOLS}, got {protocol!r}")
        self.protocol = protocol
        self.short_side, self.multiple, self.antialias = short_side, multiple, antialias

    def __call__(self, sample: dict[str, Any]) -> dict[str, Any]:
        out = to_tensors(sample)
        if self.protocol != "geminifusion":
            return out
        h, w = out["label"].shape
        rgb, depth, label = out["rgb"][None], out["depth"][None], out["label"][None, None].float()
        for size in geminifusion_size(h, w, self.short_side, self.multiple):
            if tuple(rgb.shape[-2:]) == size:
                continue
            kw = dict(size=size, mode="bilinear", align_corners=False, antialias=self.antialias)
            rgb, depth = F.interpolate(rgb, **kw), F.interpolate(depth, **kw)
            label = F.interpolate(label, size=size, mode="nearest")
        out["rgb"], out["depth"] = rgb[0], depth[0]
        out["depth_u8"] = depth[0, 0].round().clamp(0, 255).to(torch.uint8)
        out["label"] = label[0, 0].long()
        return out

    def __repr__(self) -> str:
        return f"EvalTransform(protocol={self.protocol!r})"


def collate(batch: list[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of transformed samples: tensors along a new batch dim, ``index`` as an
    int64 tensor, ``name`` as a list."""
    if not batch:
        raise ValueError("cannot collate an empty batch")
    shapes = {tuple(b["label"].shape) for b in batch}
    if len(shapes) > 1:
        raise ValueError(
            f"samples in one batch differ in size {sorted(shapes)}: use batch_size=1 for "
            "whole-image evaluation, or a TrainTransform crop"
        )
    out: dict[str, Any] = {}
    for key in batch[0]:
        values = [b[key] for b in batch]
        if isinstance(values[0], torch.Tensor):
            out[key] = torch.stack(values)
        elif isinstance(values[0], np.ndarray):
            out[key] = torch.from_numpy(np.stack(values))
        elif key == "index":
            out[key] = torch.tensor(values, dtype=torch.int64)
        else:
            out[key] = values
    return out

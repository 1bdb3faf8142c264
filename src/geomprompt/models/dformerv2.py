"""DFormerv2: the geometry-prior RGB-D encoder and the full segmenter (encoder + LightHamHead).

Reimplements DFormerv2 (Yin, Cao, Cheng, Hou, "DFormerv2: Geometry Self-Attention for RGBD
Semantic Segmentation", CVPR 2025). Original code: https://github.com/VCIP-RGBD/DFormer
(``models/encoders/DFormerv2.py``, ``models/builder.py``, ``local_configs/*/DFormerv2_*.py``); the
repository's LICENSE file is MIT, its README adds "code in this repo is for non-commercial use
only". Written from scratch; module and parameter names (``Attention``, ``Geo``, ``gamma_1`` ...)
follow the official state dict, the ``Geo.angle`` / ``Geo.decay`` buffers included, so official
checkpoints load strictly. The geometry attention lives in
:mod:`geomprompt.models.geometry_attention` (with the block); the decoder is DFormer v1's
:class:`~geomprompt.models.ham_head.LightHamHead`.

Depth is a geometry prior only: channel 0 of the normalised depth, resized to each stage's token
grid, biases the attention (no convolution ever reads it).

Input convention (the official dataloader, ``utils/dataloader/RGBXDataset.py``): RGB in *RGB*
order for SUN RGB-D with DFormerv2 and in *BGR* order for every other dataset (NYUv2), each channel
``x/255`` normalised with the ImageNet mean/std by position; depth the grey PNG on 3 channels as
``(d/255 - 0.48)/0.28``. The model records the order it was trained with in ``rgb_order``; the
builders derive it from ``dataset`` (``"sunrgbd"`` / ``"nyuv2"``; default: ``"nyuv2"`` for 40
classes, else ``"sunrgbd"``), and :class:`~geomprompt.models.segmenter.FrozenSegmenter` converts
to it. The dataset also picks the official config's decoder width (``decoder_embed_dim``: 1024 on
SUN RGB-D; 512 for S and B on NYUv2) and drop-path rate.

Any input size runs: every stride-2 step gives ``ceil(size/2)``; the official code pads nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geomprompt.models.geometry_attention import RGBDBlock, axis_distances, full_distances
from geomprompt.models.ham_head import LightHamHead
from geomprompt.models.registry import register_model

#: Per-variant architecture of the official ``DFormerv2_{S,B,L}``.
DFORMERV2_CONFIGS: dict[str, dict] = {
    "small": dict(
        dims=(64, 128, 256, 512),
        depths=(3, 4, 18, 4),
        num_heads=(4, 4, 8, 16),
        heads_ranges=(4, 4, 6, 6),
        layer_scales=(False, False, False, False),
    ),
    "base": dict(
        dims=(80, 160, 320, 512),
        depths=(4, 8, 25, 8),
        num_heads=(5, 5, 10, 16),
        heads_ranges=(5, 5, 6, 6),
        layer_scales=(False, False, True, True),
    ),
    "large": dict(
        dims=(112, 224, 448, 640),
        depths=(4, 8, 25, 8),
        num_heads=(7, 7, 14, 20),
        heads_ranges=(6, 6, 6, 6),
        layer_scales=(False, False, True, True),
    ),
}
_SHARED = dict(mlp_ratios=(4, 4, 3, 3), init_values=(2, 2, 2, 2), layer_scale_init=1e-6)

#: Variants that are not the official ones (no official checkpoint exists): ``tiny`` is the
#: demo's CPU-sized DFormerv2, DFormer-Tiny's widths and depths with DFormerv2's blocks.
UNOFFICIAL_CONFIGS: dict[str, dict] = {
    "tiny": dict(
        dims=(32, 64, 128, 256),
        depths=(3, 3, 5, 2),
        num_heads=(2, 2, 4, 8),
        heads_ranges=(4, 4, 6, 6),
        layer_scales=(False, False, False, False),
    ),
}

#: ``(decoder_embed_dim, drop_path_rate)`` of the official config per (variant, dataset).
DATASET_CONFIGS: dict[tuple[str, str], tuple[int, float]] = {
    ("small", "sunrgbd"): (1024, 0.1),
    ("base", "sunrgbd"): (1024, 0.1),
    ("large", "sunrgbd"): (1024, 0.27),
    ("small", "nyuv2"): (512, 0.25),
    ("base", "nyuv2"): (512, 0.2),
    ("large", "nyuv2"): (1024, 0.3),
    ("tiny", "sunrgbd"): (256, 0.1),
    ("tiny", "nyuv2"): (256, 0.1),
}
#: Channel order of the official dataloader for DFormerv2 per dataset.
RGB_ORDER: dict[str, str] = {"sunrgbd": "RGB", "nyuv2": "BGR"}


def default_dataset(num_classes: int) -> str:
    """The dataset a class count stands for: 40 -> ``"nyuv2"``, anything else -> ``"sunrgbd"``."""
    return "nyuv2" if num_classes == 40 else "sunrgbd"


class PatchMerging(nn.Module):
    """Stride-2 3x3 conv + BatchNorm: ``(B,H,W,C) -> (B,ceil(H/2),ceil(W/2),C')``."""

    def __init__(self, dim: int, out_dim: int) -> None:
        super().__init__()
        self.reduction = nn.Conv2d(dim, out_dim, 3, stride=2, padding=1)
        self.norm = nn.BatchNorm2d(out_dim)

    def forward(self, x: Tensor) -> Tensor:
        return self.norm(self.reduction(x.permute(0, 3, 1, 2))).permute(0, 2, 3, 1)


class BasicLayer(nn.Module):
    """One stage: blocks sharing the stage's token distances, then (stages 1-3) patch merging.

    Args:
        blocks: the stage's :class:`RGBDBlock` s.
        decomposed: the blocks use row/column attention.
        out_dim: channels after patch merging (``None``: last stage, no merging).
    """

    def __init__(self, blocks: Sequence[RGBDBlock], decomposed: bool, out_dim: int | None) -> None:
        super().__init__()
        self.blocks = nn.ModuleList(blocks)
        self.decomposed = decomposed
        dim = blocks[0].layer_norm1.normalized_shape[0]
        self.downsample = PatchMerging(dim, out_dim) if out_dim is not None else None

    def forward(self, x: Tensor, depth: Tensor) -> tuple[Tensor, Tensor]:
        """``x (B,H,W,C)``, ``depth (B,1,h,w)`` -> the stage output ``(B,H,W,C)`` and the
        next stage's input (merged, or the output again for the last stage)."""
        grid = F.interpolate(depth, size=x.shape[1:3], mode="bilinear", align_corners=False)
        distances = axis_distances(grid) if self.decomposed else full_distances(grid)
        for block in self.blocks:
            x = block(x, distances)
        return x, (x if self.downsample is None else self.downsample(x))


class PatchEmbed(nn.Module):
    """Stem: four 3x3 convs (strides 2,1,2,1) with BatchNorm, GELU between:
    ``(B,3,H,W) -> (B,H/4,W/4,C)`` (sizes rounded up)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        half = dim // 2
        self.proj = nn.Sequential(
            nn.Conv2d(3, half, 3, stride=2, padding=1),
            nn.BatchNorm2d(half),
            nn.GELU(),
            nn.Conv2d(half, half, 3, stride=1, padding=1),
            nn.BatchNorm2d(half),
            nn.GELU(),
            nn.Conv2d(half, dim, 3, stride=2, padding=1),
            nn.BatchNorm2d(dim),
            nn.GELU(),
            nn.Conv2d(dim, dim, 3, stride=1, padding=1),
            nn.BatchNorm2d(dim),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.proj(x).permute(0, 2, 3, 1)


class DFormerv2Encoder(nn.Module):
    """The DFormerv2 backbone: stem and four stages of geometry self-attention blocks.

    Args:
        dims: channels per stage.
        depths: blocks per stage.
        num_heads: attention heads per stage.
        heads_ranges: :class:`GeoPriorGen` exponent spread per stage.
        layer_scales: layer scale per stage.
        mlp_ratios: FFN expansion per stage.
        init_values: :class:`GeoPriorGen` first exponent per stage.
        layer_scale_init: initial layer-scale value.
        drop_path_rate: stochastic depth, linearly increasing over all blocks up to this value.
    """

    def __init__(
        self,
        dims: Sequence[int],
        depths: Sequence[int],
        num_heads: Sequence[int],
        heads_ranges: Sequence[float],
        layer_scales: Sequence[bool],
        mlp_ratios: Sequence[float] = (4, 4, 3, 3),
        init_values: Sequence[float] = (2, 2, 2, 2),
        layer_scale_init: float = 1e-6,
        drop_path_rate: float = 0.1,
    ) -> None:
        super().__init__()
        self.dims = tuple(dims)
        self.patch_embed = PatchEmbed(dims[0])
        rates = torch.linspace(0, drop_path_rate, sum(depths), device="cpu").tolist()
        last = len(dims) - 1
        self.layers = nn.ModuleList()
        for i, depth in enumerate(depths):
            blocks = [
                RGBDBlock(
                    dims[i],
                    num_heads[i],
                    int(mlp_ratios[i] * dims[i]),
                    decomposed=i != last,
                    init_value=init_values[i],
                    heads_range=heads_ranges[i],
                    layer_scale=layer_scales[i],
                    layer_scale_init=layer_scale_init,
                    drop_path_rate=rates[sum(depths[:i]) + j],
                )
                for j in range(depth)
            ]
            self.layers.append(BasicLayer(blocks, i != last, dims[i + 1] if i < last else None))
        self.extra_norms = nn.ModuleList(nn.LayerNorm(d) for d in dims[1:])  # eps 1e-5
        self._init_weights()

    def _init_weights(self) -> None:
        # The official init: truncated-normal (std 0.02) Linear weights, zero biases.
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def forward(self, rgb: Tensor, depth: Tensor) -> list[Tensor]:
        """``rgb (B,3,H,W)``, ``depth (B,C,H,W)`` (channel 0 read) -> four maps
        ``(B,dims[i],H/2^(i+2),W/2^(i+2))`` (sizes rounded up at each stride-2 step)."""
        x, prior = self.patch_embed(rgb), depth[:, :1]
        outs = []
        for i, layer in enumerate(self.layers):
            out, x = layer(x, prior)
            if i > 0:
                out = self.extra_norms[i - 1](out)
            outs.append(out.permute(0, 3, 1, 2).contiguous())
        return outs


class DFormerv2(nn.Module):
    """DFormerv2 segmenter: :class:`DFormerv2Encoder` + :class:`LightHamHead` on stages 2-4.

    ``state_dict()`` names are the official ones (``backbone.*``, ``decode_head.*``).

    Args:
        dims: channels per stage.
        depths: blocks per stage.
        num_heads: attention heads per stage.
        heads_ranges: geometry-prior exponent spread per stage.
        layer_scales: layer scale per stage.
        num_classes: output classes (37 SUN RGB-D, 40 NYUv2).
        mlp_ratios: FFN expansion per stage.
        init_values: geometry-prior first exponent per stage.
        layer_scale_init: initial layer-scale value.
        drop_path_rate: backbone stochastic depth.
        decoder_channels: the head's ``channels`` (the official ``decoder_embed_dim``).
        ham_channels: the head's ``ham_channels``; default ``min(512, decoder_channels)`` (512 in
            every official config).
        dropout_ratio: head dropout before the classifier.
        rgb_order: ``"RGB"`` or ``"BGR"``, the channel order the weights expect.
        dataset: the dataset whose official convention and config this model follows.
    """

    family = "dformerv2"

    def __init__(
        self,
        dims: Sequence[int],
        depths: Sequence[int],
        num_heads: Sequence[int],
        heads_ranges: Sequence[float],
        layer_scales: Sequence[bool],
        num_classes: int = 37,
        mlp_ratios: Sequence[float] = (4, 4, 3, 3),
        init_values: Sequence[float] = (2, 2, 2, 2),
        layer_scale_init: float = 1e-6,
        drop_path_rate: float = 0.1,
        decoder_channels: int = 1024,
        ham_channels: int | None = None,
        dropout_ratio: float = 0.1,
        rgb_order: str = "RGB",
        dataset: str = "sunrgbd",
    ) -> None:
        super().__init__()
        if rgb_order not in ("RGB", "BGR"):
            raise ValueError(f"rgb_order must be 'RGB' or 'BGR', got {rgb_order!r}")
        self.num_classes = num_classes
        self.rgb_order = rgb_order
        self.dataset = dataset
        self.backbone = DFormerv2Encoder(
            dims,
            depths,
            num_heads,
            heads_ranges,
            layer_scales,
            mlp_ratios,
            init_values,
            layer_scale_init,
            drop_path_rate,
        )
        self.decode_head = LightHamHead(
            in_channels=list(dims[1:]),
            num_classes=num_classes,
            ham_channels=ham_channels or min(512, decoder_channels),
            channels=decoder_channels,
            dropout_ratio=dropout_ratio,
        )

    @staticmethod
    def _check_inputs(rgb: Tensor, depth: Tensor) -> None:
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(f"DFormerv2: rgb must be (B,3,H,W), got {tuple(rgb.shape)}")
        if (
            depth.ndim != 4
            or depth.shape[1] not in (1, 3)
            or depth.shape[0] != rgb.shape[0]
            or depth.shape[-2:] != rgb.shape[-2:]
        ):
            raise ValueError(
                f"DFormerv2: depth must be (B,1,H,W) or (B,3,H,W) with the rgb's batch and size "
                f"{tuple(rgb.shape[:1])}+(C,)+{tuple(rgb.shape[-2:])}, got {tuple(depth.shape)}"
            )

    def forward_features(self, rgb: Tensor, depth: Tensor) -> list[Tensor]:
        """Backbone maps ``[(B,d0,H/4,W/4), (B,d1,H/8,W/8), (B,d2,H/16,W/16), (B,d3,H/32,W/32)]``.

        Args:
            rgb: ``(B,3,H,W)`` in ``rgb_order``, ImageNet-normalised by position.
            depth: ``(B,3,H,W)`` or ``(B,1,H,W)``, ``(d/255 - 0.48)/0.28``; channel 0 is read.
        """
        self._check_inputs(rgb, depth)
        return self.backbone(rgb, depth)

    def forward(self, rgb: Tensor, depth: Tensor) -> Tensor:
        """``rgb (B,3,H,W)``, ``depth (B,1|3,H,W)`` in the official convention -> logits
        ``(B,K,H,W)``.

        The head's NMF bases are drawn from the global torch RNG on every call (seed it for
        reproducible outputs). Logits are upsampled bilinearly (align_corners=False).
        """
        features = self.forward_features(rgb, depth)
        logits = self.decode_head(features[1:])
        return F.interpolate(logits, size=rgb.shape[-2:], mode="bilinear", align_corners=False)


def _build(
    variant: str, pretrained: bool, num_classes: int, dataset: str | None, **kwargs
) -> DFormerv2:
    if pretrained and variant in UNOFFICIAL_CONFIGS:
        raise ValueError(
            f"dformerv2_{variant} is not an official DFormerv2 variant and has no pretrained "
            "weights: train it with `geomprompt train-segmenter --segmenter "
            f"dformerv2_{variant}`, or use dformerv2_small/base/large with the official files"
        )
    if pretrained:
        from geomprompt.models.official import official_filename

        sun, nyu = (official_filename(f"dformerv2_{variant}", d) for d in ("sunrgbd", "nyuv2"))
        raise ValueError(
            f"dformerv2_{variant}: pretrained=True is not supported because nothing is "
            f"downloaded. Download the official checkpoint (e.g. {sun}, or {nyu} with "
            "num_classes=40) from the links in the DFormer README "
            "(https://github.com/VCIP-RGBD/DFormer) by hand, build the model with "
            "pretrained=False and load the file with "
            "geomprompt.models.official.load_official_checkpoint(model, path)."
        )
    dataset = dataset or default_dataset(num_classes)
    if dataset not in RGB_ORDER:
        raise ValueError(f"dataset must be one of {sorted(RGB_ORDER)}, got {dataset!r}")
    channels, rate = DATASET_CONFIGS[(variant, dataset)]
    config = {
        **{**DFORMERV2_CONFIGS, **UNOFFICIAL_CONFIGS}[variant],
        **_SHARED,
        "decoder_channels": channels,
        "drop_path_rate": rate,
        "rgb_order": RGB_ORDER[dataset],
        **kwargs,
    }
    return DFormerv2(num_classes=num_classes, dataset=dataset, **config)


@register_model
def dformerv2_tiny(
    pretrained: bool = False, num_classes: int = 37, dataset: str | None = None, **kwargs
) -> DFormerv2:
    """DFormerv2-Tiny: not an official variant (no official checkpoint), the demo's CPU-sized
    DFormerv2 (DFormer-Tiny's widths and depths, :data:`UNOFFICIAL_CONFIGS`)."""
    return _build("tiny", pretrained, num_classes, dataset, **kwargs)


@register_model
def dformerv2_small(
    pretrained: bool = False, num_classes: int = 37, dataset: str | None = None, **kwargs
) -> DFormerv2:
    """DFormerv2-S (26.97 M parameters with 37 classes). ``kwargs`` go to :class:`DFormerv2`."""
    return _build("small", pretrained, num_classes, dataset, **kwargs)


@register_model
def dformerv2_base(
    pretrained: bool = False, num_classes: int = 37, dataset: str | None = None, **kwargs
) -> DFormerv2:
    """DFormerv2-B (54.20 M parameters with 37 classes). ``kwargs`` go to :class:`DFormerv2`."""
    return _build("base", pretrained, num_classes, dataset, **kwargs)


@register_model
def dformerv2_large(
    pretrained: bool = False, num_classes: int = 37, dataset: str | None = None, **kwargs
) -> DFormerv2:
    """DFormerv2-L (95.55 M parameters with 40 classes). ``kwargs`` go to :class:`DFormerv2`."""
    return _build("large", pretrained, num_classes, dataset, **kwargs)

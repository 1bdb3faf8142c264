"""GeomPrompt and GeomPrompt-Recovery: geometric prompts for a frozen RGB-D segmenter.

Reimplements the two prompt modules of "GeomPrompt" (paper, sections 3.2 and 3.3) as released in
the authors' repository kja7/geomprompt (MIT licence); layer by layer in docs/prompt_modules.md.

* :class:`GeomPrompt` (missing depth): RGB -> ViT-S/16 tokens -> CNN decoder -> residual
  ``delta`` at 1/8 -> fixed anti-aliased x8 upsampler -> ``raw = 127.5 + s*tanh(.)`` -> normalise
  to DFormer's depth space -> PromptAdapter -> hard low-pass.
* :class:`GeomPromptRecovery` (degraded depth): the same RGB branch fused with a small depth CNN;
  ``raw = clamp(depth_0_255 + s*tanh(.), 0, 255)``, then the same refinement. It starts as the
  identity on the supplied depth (``decoder.conv3`` starts at zero).

State-dict names follow the official modules exactly, so released checkpoints load strictly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, NamedTuple

import timm
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geomprompt.constants import DEPTH_MEAN, DEPTH_STD
from geomprompt.models.depth_space import normalise_depth
from geomprompt.models.prompt_parts import (
    DepthConditionEncoder,
    ProgressiveUpsampler,
    PromptAdapter,
    PromptDecoder,
    low_pass_projection,
)
from geomprompt.models.registry import register_model

__all__ = [
    "GeomPrompt",
    "GeomPromptRecovery",
    "PromptOutput",
    "geomprompt_recovery_vits16",
    "geomprompt_vits16",
]

_PATCH = 16


def _cached_timm_weights(encoder: str) -> str | None:
    """Path of ``encoder``'s default timm weights in the local Hugging Face cache, else None."""
    try:
        from huggingface_hub import try_to_load_from_cache
    except ImportError:  # pragma: no cover - huggingface_hub ships with timm
        return None
    cfg = timm.models.get_pretrained_cfg(encoder)
    repo = getattr(cfg, "hf_hub_id", None) if cfg is not None else None
    if not repo:
        return None
    for filename in ("model.safetensors", "pytorch_model.bin"):
        path = try_to_load_from_cache(repo, filename)
        if isinstance(path, str):
            return path
    return None


def _build_encoder(
    encoder: str,
    pretrained: bool,
    image_size: int,
    dynamic_img_size: bool,
    pretrained_file: str | Path | None,
) -> nn.Module:
    """A timm ViT returning tokens (``num_classes=0``, ``global_pool=""``); never downloads."""
    kwargs = {
        "num_classes": 0,
        "global_pool": "",
        "img_size": image_size,
        "dynamic_img_size": dynamic_img_size,
    }
    if not pretrained:
        return timm.create_model(encoder, pretrained=False, **kwargs)
    path = str(pretrained_file) if pretrained_file is not None else _cached_timm_weights(encoder)
    if path is None or not Path(path).is_file():
        cfg = timm.models.get_pretrained_cfg(encoder)
        repo = getattr(cfg, "hf_hub_id", None) or f"timm/{encoder}"
        raise FileNotFoundError(
            f"pretrained=True: no local weights for timm encoder {encoder!r}"
            + (f" (looked for {path})" if path else "")
            + ". Nothing is downloaded. Place them in the Hugging Face cache, e.g. on a machine "
            f"with network: `huggingface-cli download {repo}` (then copy ~/.cache/huggingface), "
            "or pass pretrained_file='/path/to/model.safetensors' (a timm state dict), "
            "or build with pretrained=False."
        )
    return timm.create_model(
        encoder, pretrained=True, pretrained_cfg_overlay={"file": path}, **kwargs
    )


class _PromptModule(nn.Module):
    """The RGB branch, decoder, upsampler and prompt refinement shared by both modules."""

    family = "geomprompt"
    is_recovery = False
    residual_scale: Tensor
    depth_mean: Tensor
    depth_std: Tensor

    def __init__(
        self,
        encoder: str = "vit_small_patch16_224",
        pretrained: bool = False,
        image_size: int = 480,
        dynamic_img_size: bool = True,
        residual_scale: float = 15.0,
        use_adapter: bool = True,
        use_lowpass: bool = True,
        freeze_encoder: bool = False,
        lowpass_factor: int = 2,
        pretrained_file: str | Path | None = None,
        input_scale: int = 1,
        scale_size: int | None = None,
    ) -> None:
        super().__init__()
        if lowpass_factor < 1:
            raise ValueError(f"lowpass_factor must be >= 1, got {lowpass_factor}")
        if int(input_scale) != input_scale or input_scale < 1:
            raise ValueError(f"input_scale must be a positive integer, got {input_scale}")
        if scale_size is not None and scale_size < 1:
            raise ValueError(f"scale_size must be a positive side length, got {scale_size}")
        self.input_scale = int(input_scale)
        self.scale_size = int(scale_size) if scale_size else None
        self.encoder = _build_encoder(
            encoder, pretrained, image_size, dynamic_img_size, pretrained_file
        )
        patch = getattr(getattr(self.encoder, "patch_embed", None), "patch_size", None)
        if not hasattr(self.encoder, "num_prefix_tokens") or patch is None:
            raise ValueError(
                f"encoder {encoder!r} is not a timm VisionTransformer (no patch_embed / "
                "num_prefix_tokens); use e.g. 'vit_small_patch16_224'"
            )
        if tuple(patch) != (_PATCH, _PATCH):
            raise ValueError(
                f"encoder {encoder!r} has patch size {tuple(patch)}; the decoder and upsampler "
                f"restore x16 in total, so a /16 ViT is required (e.g. 'vit_small_patch16_224')"
            )
        self.image_size = image_size
        self.dynamic_img_size = dynamic_img_size
        self.use_adapter = use_adapter
        self.lowpass_factor = lowpass_factor if use_lowpass else 1
        embed_dim = int(self.encoder.embed_dim)
        self.decoder = PromptDecoder(embed_dim, 256, 1)
        self.upsampler = ProgressiveUpsampler(channels=1)
        self.register_buffer("residual_scale", torch.tensor(float(residual_scale)))
        mean = torch.full((1, 3, 1, 1), DEPTH_MEAN, dtype=torch.float32)
        self.register_buffer("depth_mean", mean)
        self.register_buffer("depth_std", torch.full((1, 3, 1, 1), DEPTH_STD, dtype=torch.float32))
        self.adapter = PromptAdapter(channels=3, hidden=16)
        if not use_adapter:
            self.adapter.requires_grad_(False)
        if freeze_encoder:
            self.encoder.requires_grad_(False)

    # ------------------------------------------------------------------ helpers
    def set_residual_scale(self, s: float) -> None:
        """Set the tanh bound ``s`` (the buffer ``residual_scale``) in place."""
        self.residual_scale.fill_(float(s))

    def _check_rgb(self, rgb: Tensor) -> None:
        if rgb.ndim != 4 or rgb.shape[1] != 3:
            raise ValueError(
                f"rgb must be an ImageNet-normalised (B,3,H,W) tensor, got {tuple(rgb.shape)}"
            )
        h, w = rgb.shape[-2:]
        if h % _PATCH or w % _PATCH:
            raise ValueError(
                f"{type(self).__name__} needs H and W that are multiples of 16, got {h}x{w}; "
                "pad the image (and depth) to a multiple of 16, or of 32 as the segmenters need"
            )
        if not self.dynamic_img_size and (h, w) != (self.image_size, self.image_size):
            raise ValueError(
                f"model built with dynamic_img_size=False accepts only "
                f"{self.image_size}x{self.image_size} inputs, got {h}x{w}; "
                "build it with dynamic_img_size=True to run at other sizes"
            )

    def scale_for(self, hw: tuple[int, int] | torch.Size) -> int:
        """The factor the ViT upsamples a ``(H, W)`` frame by: ``input_scale`` is a setting for
        the training images, whose longer side is ``scale_size`` (when not stored:
        ``image_size // input_scale``, the demo's convention). The working size it aims at,
        ``input_scale * scale_size``, is kept: the factor is
        ``floor(input_scale * scale_size / max(H, W))`` clamped to ``[1, input_scale]``, so a
        frame of the training size gets ``input_scale`` and one at least half the working size
        gets 1 (a 640x480 frame is never upsampled by a checkpoint trained on 96x128 at x2)."""
        if self.input_scale == 1:
            return 1
        reference = self.scale_size or max(1, self.image_size // self.input_scale)
        factor = (self.input_scale * reference) // max(1, int(max(hw[-2], hw[-1])))
        return int(min(self.input_scale, max(1, factor)))

    def encode_rgb(self, rgb: Tensor) -> Tensor:
        """Patch tokens as a grid: ``(B,3,H,W) -> (B,C,fH/16,fW/16)`` (prefix tokens dropped),
        ``f`` = :meth:`scale_for` of the frame.

        The grid is a channels-last view of the tokens (no copy); the decoder's convolutions run
        several times faster on CPU in that layout, with the same values.
        """
        factor = self.scale_for(rgb.shape[-2:])
        if factor > 1:
            rgb = F.interpolate(rgb, scale_factor=factor, mode="bilinear", align_corners=False)
        b, _, h, w = rgb.shape
        tokens = self.encoder.forward_features(rgb)[:, self.encoder.num_prefix_tokens :, :]
        return tokens.reshape(b, h // _PATCH, w // _PATCH, -1).permute(0, 3, 1, 2)

    def refine(self, raw: Tensor) -> Tensor:
        """0..255 prompt to the normalised prompt: ``(B,3,H,W) -> (B,3,H,W)``.

        ``(raw/255 - 0.48)/0.28``, then the PromptAdapter (if enabled) and the hard low-pass
        projection (if enabled).
        """
        prompt = (raw / 255.0 - self.depth_mean) / self.depth_std
        if self.use_adapter:
            prompt = self.adapter(prompt)
        return low_pass_projection(prompt, self.lowpass_factor)

    def residual(self, delta: Tensor, hw: tuple[int, int] | torch.Size | None = None) -> Tensor:
        """``s*tanh(upsample(delta))``: ``(B,1,H/8,W/8) -> (B,1,H,W)``.

        With an upsampled ViT input (:meth:`scale_for` f > 1 of the frame ``hw``), delta is
        ``(B,1,fH/8,fW/8)`` and the upsampled residual is average-pooled by f back to
        ``(B,1,H,W)``; ``hw=None``: no pooling.
        """
        r = self.residual_scale * torch.tanh(self.upsampler(delta))
        factor = r.shape[-1] // int(hw[-1]) if hw is not None else 1
        return F.avg_pool2d(r, factor) if factor > 1 else r

    def extra_repr(self) -> str:
        return (
            f"residual_scale={float(self.residual_scale):g}, use_adapter={self.use_adapter}, "
            f"lowpass_factor={self.lowpass_factor}, input_scale={self.input_scale}, "
            f"scale_size={self.scale_size}"
        )


class PromptOutput(NamedTuple):
    """What a prompt module returns; a tuple, so ``prompt, delta, raw = module(rgb)`` works.

    Attributes:
        prompt: ``(B,3,H,W)`` the segmenter's depth input, in DFormer's normalised depth space.
        delta: ``(B,1,H/8,W/8)`` the decoder's residual (before ``s*tanh``).
        raw: ``(B,3,H,W)`` the prompt on the 8-bit depth scale (0..255, near = 0).
    """

    prompt: Tensor
    delta: Tensor
    raw: Tensor


class GeomPrompt(_PromptModule):
    """Predicts a geometric prompt from RGB alone (the missing-depth setting).

    ``forward(rgb)`` maps ImageNet-normalised RGB ``(B,3,H,W)`` (H, W multiples of 16) to
    ``(prompt, delta, raw)``: ``prompt (B,3,H,W)`` in DFormer's normalised depth space,
    ``delta (B,1,H/8,W/8)`` the decoder's residual, ``raw (B,3,H,W)`` on the 0..255 scale with
    ``|raw - 127.5| <= s``.

    Args:
        encoder: any timm /16 ViT name (``"vit_small_patch16_224"`` in the paper).
        pretrained: load the encoder's timm weights from the local cache (never downloads).
        image_size: the ViT's ``img_size`` (sets the position-embedding grid; 480 in the paper).
        dynamic_img_size: let the ViT run at any multiple-of-16 size (pos-embed resampling).
        residual_scale: initial tanh bound ``s`` (training ramps it 15 -> 80).
        use_adapter: apply the PromptAdapter (ablation switch).
        use_lowpass: apply the hard low-pass projection (ablation switch).
        freeze_encoder: ``requires_grad_(False)`` on the ViT (the "frozen ViT" ablation).
        lowpass_factor: pooling factor of the low-pass projection (2).
        pretrained_file: explicit timm weights file used when ``pretrained=True``.
        input_scale: the ViT sees the RGB bilinearly upsampled by this integer factor (1 in the
            paper). For small images, e.g. 96x128 (only 6x8 tokens at /16), 2 gives the token
            density of a 480x640 frame per scene detail; the residual is pooled back to HxW.
            A setting for the training size: larger frames get less (:meth:`scale_for`).
        scale_size: the longer side of the training images ``input_scale`` was chosen for
            (``None``: ``image_size // input_scale``).
    """

    gray_mean: Tensor

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.register_buffer("gray_mean", torch.tensor(127.5))

    def forward(self, rgb: Tensor) -> PromptOutput:
        """``(B,3,H,W) -> ((B,3,H,W), (B,1,H/8,W/8), (B,3,H,W))`` = (prompt, delta, raw)."""
        self._check_rgb(rgb)
        delta = self.decoder(self.encode_rgb(rgb))
        raw = (self.gray_mean + self.residual(delta, rgb.shape[-2:])).expand(-1, 3, -1, -1)
        raw = raw.contiguous()
        return PromptOutput(self.refine(raw), delta, raw)


class GeomPromptRecovery(_PromptModule):
    """Repairs a degraded depth map with RGB guidance (the broken-depth setting).

    ``forward(rgb, depth)`` takes ImageNet-normalised RGB ``(B,3,H,W)`` and the degraded depth
    *normalised* to DFormer's space, ``(d/255 - 0.48)/0.28``, ``(B,3,H,W)`` (or ``(B,1,H,W)``,
    repeated to 3 channels), and returns ``(prompt, delta, raw)`` like :class:`GeomPrompt` with
    ``raw = clamp(d + s*tanh(upsample(delta)), 0, 255)``. Use :meth:`forward_u8` for 0..255 depth.

    Args: as :class:`GeomPrompt`.
    """

    is_recovery = True

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        embed_dim = int(self.encoder.embed_dim)
        self.depth_encoder = DepthConditionEncoder(in_channels=3, hidden=32, out_channels=64)
        self.fuser = nn.Conv2d(embed_dim + 64, embed_dim, kernel_size=1)
        nn.init.zeros_(self.decoder.conv3.weight)
        nn.init.zeros_(self.decoder.conv3.bias)

    def _check_depth(self, rgb: Tensor, depth: Tensor) -> Tensor:
        if depth.ndim != 4 or depth.shape[1] not in (1, 3):
            raise ValueError(
                f"depth must be (B,1,H,W) or (B,3,H,W), got {tuple(depth.shape)}; "
                "add batch/channel dimensions"
            )
        if depth.shape[0] != rgb.shape[0] or depth.shape[-2:] != rgb.shape[-2:]:
            raise ValueError(
                f"depth {tuple(depth.shape)} does not match rgb {tuple(rgb.shape)} in batch or "
                "size; resize the depth to the RGB size (nearest) first"
            )
        if not depth.is_floating_point():
            raise ValueError(
                "forward() takes the normalised depth (float, (d/255-0.48)/0.28); "
                "use forward_u8() for 0..255 depth"
            )
        return depth.expand(-1, 3, -1, -1) if depth.shape[1] == 1 else depth

    def forward(self, rgb: Tensor, depth: Tensor) -> PromptOutput:
        """``(B,3,H,W), (B,3,H,W) -> ((B,3,H,W), (B,1,H/8,W/8), (B,3,H,W))``."""
        self._check_rgb(rgb)
        depth = self._check_depth(rgb, depth)
        rgb_features = self.encode_rgb(rgb)
        depth_features = self.depth_encoder(depth.contiguous(memory_format=torch.channels_last))
        if depth_features.shape[-2:] != rgb_features.shape[-2:]:
            depth_features = F.interpolate(
                depth_features, size=rgb_features.shape[-2:], mode="bilinear", align_corners=False
            )
        fused = torch.cat([rgb_features, depth_features], dim=1)
        delta = self.decoder(self.fuser(fused.contiguous(memory_format=torch.channels_last)))
        depth_raw = (depth * self.depth_std + self.depth_mean) * 255.0
        raw = (depth_raw + self.residual(delta, rgb.shape[-2:])).clamp(0.0, 255.0)
        return PromptOutput(self.refine(raw), delta, raw)

    def normalise_depth(self, depth_u8: Tensor) -> Tensor:
        """0..255 depth (uint8 or float) to the normalised input in this module's dtype:
        ``(B,1|3,H,W) -> (B,3,H,W)`` (:func:`~geomprompt.models.depth_space.normalise_depth`)."""
        return normalise_depth(depth_u8, self.depth_mean.dtype)

    def forward_u8(self, rgb: Tensor, depth_u8: Tensor) -> PromptOutput:
        """Like :meth:`forward` with depth on the 0..255 scale, ``(B,1|3,H,W)``."""
        return self(rgb, self.normalise_depth(depth_u8))


def _options(kwargs: dict[str, Any]) -> dict[str, Any]:
    allowed = {
        "encoder",
        "image_size",
        "dynamic_img_size",
        "residual_scale",
        "use_adapter",
        "use_lowpass",
        "freeze_encoder",
        "lowpass_factor",
        "pretrained_file",
        "input_scale",
        "scale_size",
    }
    unknown = sorted(set(kwargs) - allowed)
    if unknown:
        raise TypeError(f"unknown GeomPrompt option(s) {unknown}; valid: {sorted(allowed)}")
    return kwargs


@register_model
def geomprompt_vits16(pretrained: bool = False, **kwargs: Any) -> GeomPrompt:
    """GeomPrompt with a ViT-S/16 encoder (23.41 M parameters at ``image_size=480``).

    ``pretrained`` loads only the ViT's timm ImageNet weights, from the local cache.
    """
    return GeomPrompt(pretrained=pretrained, **_options(kwargs))


@register_model
def geomprompt_recovery_vits16(pretrained: bool = False, **kwargs: Any) -> GeomPromptRecovery:
    """GeomPrompt-Recovery with a ViT-S/16 encoder (23.68 M parameters at ``image_size=480``).

    ``pretrained`` loads only the ViT's timm ImageNet weights, from the local cache.
    """
    return GeomPromptRecovery(pretrained=pretrained, **_options(kwargs))

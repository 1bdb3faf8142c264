"""The frozen-segmenter wrapper: one input convention for every RGB-D segmenter family.

Callers pass ImageNet-normalised RGB in RGB order and depth on the 8-bit scale (0..255, near = 0),
or a normalised GeomPrompt prompt; the wrapper converts to what each family was trained on
(VCIP-RGBD/DFormer, JiaDingCN/GeminiFusion; see docs/segmenters.md):

* DFormer v1: BGR channel order, each channel ``x/255`` normalised with the ImageNet statistics
  *by position*; depth ``(d/255 - 0.48)/0.28`` on 3 channels. A normalised prompt is already in
  that space.
* DFormerv2: the channel order its weights were trained with (``model.rgb_order``: RGB for the
  SUN RGB-D checkpoints, BGR for NYUv2, as the official dataloader reads them; see
  :mod:`geomprompt.models.dformerv2`), statistics by position; depth as for DFormer v1 (only
  channel 0 is read, as a geometry prior), so a normalised prompt goes in unchanged.
* GeminiFusion: RGB order, ImageNet-normalised; depth ``d/255`` on 3 channels (no mean/std), so a
  prompt is un-normalised first (``p*0.28 + 0.48``) and clamped to [0, 1], as the authors do.
* The authors feed DFormer ``rgb.flip(1)`` of the ImageNet-normalised tensor (each channel keeps
  its own statistics); we follow the official DFormer pipeline (statistics by position), which
  the released checkpoints were trained and evaluated with.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from geomprompt.constants import DEPTH_MEAN, DEPTH_STD, IMAGENET_MEAN, IMAGENET_STD
from geomprompt.models.depth_space import normalise_depth

#: The segmenter families the wrapper knows (the models' ``family`` attribute).
SEGMENTER_FAMILIES: tuple[str, ...] = ("dformer", "dformerv2", "geminifusion")


def _stats(device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
    mean = torch.tensor(IMAGENET_MEAN, device=device, dtype=dtype).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device, dtype=dtype).view(1, 3, 1, 1)
    return mean, std


def _three_channels(depth: Tensor) -> Tensor:
    if depth.ndim != 4 or depth.shape[1] not in (1, 3):
        raise ValueError(f"depth must be (B,1,H,W) or (B,3,H,W), got {tuple(depth.shape)}")
    return depth.expand(-1, 3, -1, -1) if depth.shape[1] == 1 else depth


class FrozenSegmenter(nn.Module):
    """A DFormer, DFormerv2 or GeminiFusion model behind one convention, frozen by default.

    Freezing sets ``requires_grad_(False)`` and keeps the wrapped model in eval mode even when an
    enclosing module calls ``.train()`` (so BatchNorm statistics never move).

    Args:
        model: a model from ``create_model("dformer_*" | "dformerv2_*" | "geminifusion_*")``.
        freeze: freeze it (the method's setting). ``False`` is for ``train-segmenter``.
    """

    def __init__(self, model: nn.Module, freeze: bool = True) -> None:
        super().__init__()
        family = getattr(model, "family", None)
        if family not in SEGMENTER_FAMILIES:
            raise ValueError(
                f"FrozenSegmenter wraps DFormerv2, DFormer or GeminiFusion models, got "
                f"{type(model).__name__} (family {family!r})"
            )
        self.model = model
        self.family: str = family
        #: Channel order of the wrapped model's RGB input (DFormer v1: always BGR).
        self.rgb_order: str = (
            "RGB" if family == "geminifusion" else getattr(model, "rgb_order", "BGR")
        )
        self.num_classes: int = int(model.num_classes)
        self.frozen = freeze
        if freeze:
            self.model.requires_grad_(False)
            self.model.eval()

    @property
    def model_name(self) -> str:
        return getattr(self.model, "model_name", type(self.model).__name__)

    def train(self, mode: bool = True) -> FrozenSegmenter:
        super().train(mode)
        if self.frozen:
            self.model.eval()
        return self

    # ----------------------------------------------------------------- input conventions
    def rgb_input(self, rgb: Tensor) -> Tensor:
        """ImageNet-normalised RGB ``(B,3,H,W)`` -> this family's RGB input ``(B,3,H,W)``."""
        if self.rgb_order == "RGB":
            return rgb
        mean, std = _stats(rgb.device, rgb.dtype)
        unit = rgb * std + mean  # 0..1, RGB order
        bgr = unit.flip(1)
        return (bgr - mean) / std  # RGB-order statistics applied by position, as DFormer does

    def depth_input_from_u8(self, depth: Tensor) -> Tensor:
        """8-bit-scale depth ``(B,1|3,H,W)`` in 0..255 -> this family's depth input ``(B,3,H,W)``."""
        if self.family == "geminifusion":
            return _three_channels(depth).float() / 255.0
        return normalise_depth(depth)

    def depth_input_from_prompt(self, prompt: Tensor) -> Tensor:
        """Normalised prompt ``(B,3,H,W)`` (DFormer depth space) -> this family's depth input."""
        if self.family == "geminifusion":
            # The authors clamp to GeminiFusion's depth range [0, 1] after un-normalising.
            return (prompt * DEPTH_STD + DEPTH_MEAN).clamp(0.0, 1.0)
        return prompt

    # ------------------------------------------------------------------------ forward
    def forward_native(self, rgb_in: Tensor, depth_in: Tensor) -> Tensor:
        """Inputs already in this family's convention -> logits at the model's own resolution
        (DFormer: full; GeminiFusion: the ensemble at 1/4)."""
        return self.model(rgb_in, depth_in)

    def forward(
        self,
        rgb: Tensor,
        depth: Tensor | None = None,
        prompt: Tensor | None = None,
        all_outputs: bool = False,
    ) -> Tensor | list[Tensor]:
        """Segment. Exactly one of ``depth`` (0..255) and ``prompt`` (normalised) is given.

        Args:
            rgb: ``(B,3,H,W)`` ImageNet-normalised, RGB order.
            depth: ``(B,1|3,H,W)`` on the 8-bit scale.
            prompt: ``(B,3,H,W)`` normalised prompt from a GeomPrompt module.
            all_outputs: return every supervised output (GeminiFusion: RGB, depth and ensemble
                logits; DFormer: its one output) as a list, for training.

        Returns:
            Logits ``(B,K,H,W)`` at the input resolution (bilinear, align_corners=False).
        """
        if (depth is None) == (prompt is None):
            raise ValueError("pass exactly one of depth= (0..255) or prompt= (normalised)")
        depth_in = (
            self.depth_input_from_u8(depth)
            if depth is not None
            else self.depth_input_from_prompt(prompt)
        )
        rgb_in = self.rgb_input(rgb)
        if all_outputs and self.family == "geminifusion":
            outputs = list(self.model.forward_all(rgb_in, depth_in))
        else:
            outputs = [self.forward_native(rgb_in, depth_in)]
        size = rgb.shape[-2:]
        outputs = [
            o
            if o.shape[-2:] == size
            else F.interpolate(o, size=size, mode="bilinear", align_corners=False)
            for o in outputs
        ]
        return outputs if all_outputs else outputs[0]

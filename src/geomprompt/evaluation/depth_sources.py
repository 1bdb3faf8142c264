"""What goes into the frozen segmenter's depth input: every depth source of the paper.

For "GeomPrompt" (authors' code kja7/geomprompt, MIT; docs/evaluation.md). A source does two
things per test image:

1. :meth:`DepthSource.depth_map` makes the 8-bit depth ``(H,W)`` at the image's native size from
   the raw sample (GT depth, zeros, the corrupted GT depth, a depth estimator's output, a
   handcrafted control), or ``None`` for GeomPrompt, which needs none. The data transform then
   resizes it like the dataset's own depth (``geminifusion`` protocol).
2. :meth:`DepthSource.forward` is the ``forward(rgb, depth)`` that the protocols call once per
   scale and flip; prompt sources recompute the prompt there from the (resized, flipped) RGB.

Sources: ``gt``; ``zeros`` (RGB only: depth 0 before normalisation, as the paper); ``broken``
(the corrupted depth itself); ``geomprompt``; ``recovery`` (GeomPrompt-Recovery on the corrupted
depth); ``da2``, ``da2-metric-indoor`` (Depth Anything V2); ``metric3d`` (Metric3Dv2 ViT-S, ONNX);
``luminance``, ``canny``, ``laplacian``, ``scharr`` (handcrafted controls).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from geomprompt.baselines.handcrafted import HANDCRAFTED, HandcraftedParams, handcrafted_depth
from geomprompt.baselines.sources import SOURCES
from geomprompt.constants import PROMPT_FLAGS

__all__ = [
    "CORRUPTED_SOURCES",
    "DEPTH_SOURCES",
    "ROUTED_SOURCES",
    "PROMPT_SOURCES",
    "DepthSource",
    "build_depth_source",
]

#: Every ``--depth-source``, with a one-line description (from the registry,
#: :mod:`geomprompt.baselines.sources`).
DEPTH_SOURCES: dict[str, str] = {s.name: s.description for s in SOURCES}
#: Sources beyond the paper's that ``--depth-source`` also takes: ``auto``
#: (:mod:`geomprompt.evaluation.routed`): per image, the router picks the depth as it is,
#: Recovery or GeomPrompt (needs both checkpoints; ``--router``; ``--corruption stream``).
ROUTED_SOURCES: dict[str, str] = {
    "auto": "per image, the router judges the depth and picks it as is, Recovery or GeomPrompt "
    "(--prompt-checkpoint, --recovery-checkpoint, --router; --corruption NAME|stream)"
}
PROMPT_SOURCES = ("geomprompt", "recovery")
CORRUPTED_SOURCES = ("broken", "recovery")


def _load_prompt(
    prompt: str | os.PathLike | nn.Module, source: str, segmenter_name: str | None
) -> tuple[nn.Module, dict[str, Any]]:
    """The prompt module of ``source`` (``geomprompt`` / ``recovery``) and its info, through
    :func:`geomprompt.models.io.load_prompt_checkpoint` (method and segmenter checked there;
    a checkpoint of the other method also gets the ``--depth-source`` to use it with).

    Returns:
        ``(module in eval mode, info)`` where ``info`` has ``prompt_checkpoint``,
        ``prompt_variant`` and ``prompt_options``.
    """
    from geomprompt.models.io import PromptMethodError, load_prompt_checkpoint

    try:
        ckpt = load_prompt_checkpoint(prompt, source, segmenter_name)
    except PromptMethodError as err:
        raise PromptMethodError(
            f"{err}, or use --depth-source {err.found} with it", err.found, err.wanted
        ) from None
    return ckpt.module, ckpt.info


class DepthSource:
    """One depth source bound to a frozen segmenter (see the module docstring).

    Build it with :func:`build_depth_source`.
    """

    def __init__(
        self,
        name: str,
        segmenter: nn.Module,
        *,
        prompt: nn.Module | None = None,
        estimator: Any = None,
        corruption: str | None = None,
        severity: float | None = None,
        seed: int = 12345,
        handcrafted: HandcraftedParams | None = None,
        info: dict[str, Any] | None = None,
    ) -> None:
        self.name = name
        self.segmenter = segmenter
        self.prompt = prompt
        self.estimator = estimator
        self.corruption = corruption
        self.severity = severity
        self.seed = seed
        self.handcrafted = handcrafted
        self.info = dict(info or {})

    # --------------------------------------------------------------- per-image depth
    def depth_map(self, raw: dict[str, Any]) -> np.ndarray | None:
        """8-bit depth ``(H,W)`` uint8 for a raw sample (``rgb`` (H,W,3) uint8, ``depth_u8``,
        ``index``), or ``None`` when the source needs no depth (``geomprompt``)."""
        name = self.name
        if name == "geomprompt":
            return None
        if name in ("gt", "broken", "recovery"):
            depth = np.asarray(raw["depth_u8"])
            if depth.dtype != np.uint8:
                raise ValueError(f"sample {raw.get('name')}: depth_u8 must be uint8")
            if name == "gt":
                return depth
            from geomprompt.corruptions import corrupt, eval_rng

            rng = eval_rng(int(raw["index"]), self.seed)
            return corrupt(depth, self.corruption, float(self.severity), rng)
        rgb = np.asarray(raw["rgb"])
        if name == "zeros":
            return np.zeros(rgb.shape[:2], np.uint8)
        if name in HANDCRAFTED:
            return handcrafted_depth(rgb, name, self.handcrafted)
        return self.estimator.depth_u8(rgb)

    # ------------------------------------------------------------------- the model
    def _outputs(self, rgb: Tensor, depth: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """The prompt module's ``(prompt, delta, raw)``."""
        if self.name == "recovery":
            return self.prompt.forward_u8(rgb, depth)
        return self.prompt(rgb)

    def _prompt(self, rgb: Tensor, depth: Tensor | None) -> Tensor:
        return self._outputs(rgb, depth)[0]

    def forward(self, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """``(B,3,h,w)``, ``(B,1,h,w)`` 0..255 or None -> native logits (DFormer: ``(B,K,h,w)``;
        GeminiFusion: the ensemble at ``h/4 x w/4``). ``h, w`` multiples of 32."""
        seg = self.segmenter
        if self.prompt is not None:
            depth_in = seg.depth_input_from_prompt(self._prompt(rgb, depth))
        else:
            if depth is None:
                raise ValueError(f"depth source {self.name} produced no depth")
            depth_in = seg.depth_input_from_u8(depth)
        return seg.forward_native(seg.rgb_input(rgb), depth_in)

    __call__ = forward

    @torch.no_grad()
    def depth_view(self, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """The depth a figure shows, on the 8-bit scale: ``(B,3,H,W), (B,1,H,W)|None ->
        (B,1,H,W)``. A depth map as it is; a prompt module's ``raw`` 0..255 prediction (before
        the PromptAdapter, whose unbounded output channels need not look like depth)."""
        if self.prompt is None:
            return depth.float()
        from geomprompt.data.transforms import pad_to_multiple

        h, w = rgb.shape[-2:]
        d = pad_to_multiple(depth) if depth is not None else None
        raw = self._outputs(pad_to_multiple(rgb), d)[2]
        return raw[:, :1, :h, :w].float()

    def metadata(self) -> dict[str, Any]:
        out: dict[str, Any] = {"depth_source": self.name}
        out.update(self.info)
        if self.estimator is not None and hasattr(self.estimator, "describe"):
            out["depth_model"] = self.estimator.describe()
        if self.name in HANDCRAFTED:
            from dataclasses import asdict

            out["handcrafted_params"] = asdict(self.handcrafted or HandcraftedParams())
        return out


def build_depth_source(
    name: str,
    segmenter: nn.Module,
    *,
    prompt_checkpoint: str | os.PathLike | nn.Module | None = None,
    recovery_checkpoint: str | os.PathLike | nn.Module | None = None,
    corruption: str | None = None,
    severity: float | None = None,
    depth_model: Any = None,
    device: str | torch.device = "cpu",
    seed: int = 12345,
    handcrafted: HandcraftedParams | None = None,
    da2_input_size: int = 518,
    focal: float | None = None,
    amp: bool = True,
    router: Any = None,
) -> DepthSource:
    """Build the depth source ``name`` (one of :data:`DEPTH_SOURCES`, or ``auto``) for a frozen
    segmenter.

    Args:
        name: the source.
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        prompt_checkpoint: ``geomprompt``: the GeomPrompt checkpoint path or built module
            (checked by :func:`geomprompt.models.io.load_prompt_checkpoint`). For ``recovery``
            it is still taken in place of ``recovery_checkpoint``.
        recovery_checkpoint: ``recovery``: the GeomPrompt-Recovery checkpoint or module.
        corruption, severity: ``broken`` / ``recovery``: which corruption, how strong.
        depth_model: ``da2*``: a local folder, cached HF id or built ``transformers`` model;
            ``metric3d``: the ONNX file (or folder); ``None`` looks in the HF cache.
        device: where the prompt module / estimator runs.
        seed: evaluation seed of the corruptions (image ``i`` uses ``seed + i*10007``).
        handcrafted: operator settings of the handcrafted controls.
        da2_input_size: Depth Anything V2's resize target (518).
        focal: Metric3D focal length in pixels (default: the Kinect's 518.86).
        amp: float16 autocast for Depth Anything on CUDA.
        router: ``auto``: the router (``router.json``, its folder, or ``None``: default rules).
    """
    if name == "auto":
        from geomprompt.evaluation.routed import build_auto_source

        return build_auto_source(
            segmenter, prompt_checkpoint, recovery_checkpoint, router, corruption, severity,
            device, seed,
        )  # fmt: skip
    if name not in DEPTH_SOURCES:
        raise ValueError(f"unknown depth source {name!r}; choose one of {', '.join(DEPTH_SOURCES)}")
    if name in CORRUPTED_SOURCES:
        from geomprompt.corruptions import list_corruptions

        if corruption is None or severity is None:
            raise ValueError(
                f"--depth-source {name} needs --corruption and --severity (corruptions: "
                f"{', '.join(list_corruptions())}; severity in [0, 1])"
            )
        if corruption not in list_corruptions():
            raise ValueError(
                f"unknown corruption {corruption!r}; choose one of {', '.join(list_corruptions())}"
            )
    elif corruption is not None:
        raise ValueError(
            f"--corruption applies to the broken and recovery sources only, not {name}; use "
            "--depth-source broken to evaluate the corrupted depth itself"
        )
    for flag, given in (
        ("--prompt-checkpoint", prompt_checkpoint),
        ("--recovery-checkpoint", recovery_checkpoint),
    ):
        if given is not None and name not in PROMPT_SOURCES:
            raise ValueError(
                f"{flag} is only used by the geomprompt / recovery sources, not {name}"
            )
    if name == "geomprompt" and recovery_checkpoint is not None:
        raise ValueError(
            "--recovery-checkpoint is for --depth-source recovery; --depth-source geomprompt "
            "takes --prompt-checkpoint"
        )
    if name == "recovery" and recovery_checkpoint is not None:
        if prompt_checkpoint is not None:
            raise ValueError("--depth-source recovery takes one --recovery-checkpoint, not both")
        prompt_checkpoint = recovery_checkpoint
    prompt, estimator, info = None, None, {}
    if name in PROMPT_SOURCES:
        if prompt_checkpoint is None:
            raise ValueError(
                f"--depth-source {name} needs {PROMPT_FLAGS[name]} (a folder written by "
                f"`geomprompt train --method {name}`, or its run folder)"
            )
        seg_name = getattr(getattr(segmenter, "model", segmenter), "model_name", None)
        prompt, info = _load_prompt(prompt_checkpoint, name, seg_name)
        prompt = prompt.to(device)
    elif name in ("da2", "da2-metric-indoor"):
        from geomprompt.baselines.depth_anything import DepthAnythingV2

        kind = "metric" if name == "da2-metric-indoor" else "relative"
        estimator = DepthAnythingV2(
            depth_model, name=name, kind=kind, device=device, input_size=da2_input_size, fp16=amp
        )
    elif name == "metric3d":
        from geomprompt.baselines.metric3d import DEFAULT_FOCAL, Metric3DOnnx

        estimator = Metric3DOnnx(
            depth_model, device=str(device), focal=DEFAULT_FOCAL if focal is None else focal
        )
    return DepthSource(
        name,
        segmenter,
        prompt=prompt,
        estimator=estimator,
        corruption=corruption,
        severity=None if severity is None else float(severity),
        seed=seed,
        handcrafted=handcrafted,
        info=info,
    )

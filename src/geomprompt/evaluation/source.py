"""The depth source interface of the evaluation: what goes into the frozen segmenter's depth input.

For "GeomPrompt" (authors' code kja7/geomprompt, MIT; docs/evaluation.md). A source does two
things per test image:

1. :meth:`DepthSource.frame` makes the image's :class:`DepthFrame`: the 8-bit depth ``(H,W)`` at
   the image's native size from the raw sample (GT depth, zeros, the corrupted GT depth, a depth
   estimator's output, a handcrafted control; ``None`` for GeomPrompt, which needs none) and the
   route its passes take (``sensor``, ``recovery`` or ``geomprompt``). The data transform then
   resizes the depth like the dataset's own depth (``geminifusion`` protocol).
2. :meth:`DepthSource.forward` is the ``forward(rgb, depth)`` that the protocols call once per
   scale and flip, on the frame's route (:func:`geomprompt.routing.inference.route_logits`);
   prompt routes recompute the prompt there from the (resized, flipped) RGB.

Sources are built by :func:`geomprompt.evaluation.depth_sources.build_depth_source`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from geomprompt import runtime
from geomprompt.baselines.handcrafted import HANDCRAFTED, HandcraftedParams, handcrafted_depth
from geomprompt.routing.inference import route_logits, route_prompt

__all__ = ["DepthFrame", "DepthSource"]


class DepthFrame(NamedTuple):
    """One test image as a depth source prepares it."""

    #: ``(H,W)`` uint8 at the image's native size, or ``None`` (the ``geomprompt`` route).
    depth: np.ndarray | None
    #: ``sensor``, ``recovery`` or ``geomprompt``: what every protocol pass of the image runs.
    route: str


def _route_of(name: str) -> str:
    return name if name in ("geomprompt", "recovery") else "sensor"


class DepthSource:
    """One depth source bound to a frozen segmenter (see the module docstring).

    Args:
        name: the source (``--depth-source``).
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        prompt: ``geomprompt`` / ``recovery``: the prompt module.
        estimator: ``da2*`` / ``metric3d``: the depth estimator (``depth_u8(rgb)``).
        corruption, severity: ``broken`` / ``recovery``: the corruption of the GT depth.
        seed: the evaluation's ``--seed``: image ``i``'s corruption draws from
            ``eval_rng(i, runtime.eval_seed(seed))``.
        handcrafted: operator settings of the handcrafted controls.
        info: stored in :meth:`metadata` (checkpoint paths, ...).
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
        seed: int = 0,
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
    def frame(self, raw: dict[str, Any]) -> DepthFrame:
        """The image's depth (:meth:`depth_map`) and the route of this source."""
        return DepthFrame(self.depth_map(raw), _route_of(self.name))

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

            rng = eval_rng(int(raw["index"]), runtime.eval_seed(self.seed))
            return corrupt(depth, self.corruption, float(self.severity), rng)
        rgb = np.asarray(raw["rgb"])
        if name == "zeros":
            return np.zeros(rgb.shape[:2], np.uint8)
        if name in HANDCRAFTED:
            return handcrafted_depth(rgb, name, self.handcrafted)
        return self.estimator.depth_u8(rgb)

    # ------------------------------------------------------------------- the model
    def modules(self) -> tuple[nn.Module | None, nn.Module | None]:
        """``(GeomPrompt, GeomPrompt-Recovery)`` this source holds (``None`` where it has none)."""
        if self.name == "recovery":
            return None, self.prompt
        return (self.prompt, None) if self.name == "geomprompt" else (None, None)

    def forward(self, rgb: Tensor, depth: Tensor | None, route: str | None = None) -> Tensor:
        """``(B,3,h,w)``, ``(B,1,h,w)`` 0..255 or None -> native logits (DFormer: ``(B,K,h,w)``;
        GeminiFusion: the ensemble at ``h/4 x w/4``) on ``route`` (default: this source's, see
        :meth:`frame`). ``h, w`` multiples of 32."""
        route = route or _route_of(self.name)
        if route == "sensor" and depth is None:
            raise ValueError(f"depth source {self.name} produced no depth")
        return route_logits(route, self.segmenter, rgb, depth, *self.modules())

    __call__ = forward

    @torch.no_grad()
    def depth_view(self, rgb: Tensor, depth: Tensor | None, route: str | None = None) -> Tensor:
        """The depth a figure shows, on the 8-bit scale: ``(B,3,H,W), (B,1,H,W)|None ->
        (B,1,H,W)``. A depth map as it is; a prompt module's ``raw`` 0..255 prediction (before
        the PromptAdapter, whose unbounded output channels need not look like depth)."""
        route = route or _route_of(self.name)
        if route == "sensor":
            return depth.float()
        from geomprompt.data.transforms import pad_to_multiple

        h, w = rgb.shape[-2:]
        d = pad_to_multiple(depth) if depth is not None else None
        raw = route_prompt(route, pad_to_multiple(rgb), d, *self.modules())[2]
        return raw[:, :1, :h, :w].float()

    def metadata(self) -> dict[str, Any]:
        """What the result records of this source (its name, checkpoints, estimator, ...)."""
        out: dict[str, Any] = {"depth_source": self.name}
        out.update(self.info)
        if self.estimator is not None and hasattr(self.estimator, "describe"):
            out["depth_model"] = self.estimator.describe()
        if self.name in HANDCRAFTED:
            from dataclasses import asdict

            out["handcrafted_params"] = asdict(self.handcrafted or HandcraftedParams())
        return out

"""What one call of :class:`~geomprompt.predict.Pipeline` returns: :class:`PipelineResult`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from torch import Tensor

__all__ = ["PipelineResult", "default_class_names"]


@dataclass
class PipelineResult:
    """The segmentation of one image of size ``H x W`` into ``K`` classes.

    Attributes:
        labels: ``(H,W)`` int64 class indices (0-based, into ``class_names``).
        logits: ``(K,H,W)`` float32 logits at the image size (CPU).
        prompt: ``(H,W)`` uint8, the depth-like input the segmenter saw (0..255, near = 0).
        depth_source: ``"geomprompt"``, ``"recovery"`` or ``"depth"``.
        class_names: names of the ``K`` classes.
        timings_ms: ``{"prompt", "segmenter", "total"}`` (and ``"health"`` with a route).
        warnings: problems that were handled (e.g. a depth map resized to the image).
        route: with ``route=`` set, the route taken: ``sensor``, ``recovery`` or ``geomprompt``.
        health: with ``route=`` set, the depth's health and each route's expected mIoU
            (:meth:`geomprompt.routing.router.RouteDecision.to_dict`).
    """

    labels: np.ndarray
    logits: Tensor
    prompt: np.ndarray
    depth_source: str
    class_names: list[str]
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    route: str | None = None
    health: dict[str, Any] | None = None

    @property
    def probabilities(self) -> Tensor:
        """Softmax over classes, ``(K,H,W)``."""
        return self.logits.softmax(dim=0)

    def summary(self) -> dict[str, Any]:
        """JSON-ready description: size, depth source, class pixel fractions, timings."""
        counts = np.bincount(self.labels.ravel(), minlength=len(self.class_names))
        total = max(1, int(counts.sum()))
        present = {
            self.class_names[k]: round(int(c) / total, 6)
            for k, c in sorted(enumerate(counts), key=lambda kc: -kc[1])
            if c > 0
        }
        return {
            "height": int(self.labels.shape[0]),
            "width": int(self.labels.shape[1]),
            "depth_source": self.depth_source,
            "class_pixel_fractions": present,
            "prompt_mean": float(self.prompt.mean()),
            "prompt_std": float(self.prompt.std()),
            "timings_ms": self.timings_ms,
            "warnings": self.warnings,
            **({"route": self.route, "routing": self.health} if self.route is not None else {}),
        }


def default_class_names(k: int) -> list[str]:
    """SUN RGB-D's or NYUv2's class names for a segmenter of ``k`` classes, else ``classN``."""
    from geomprompt.data.classes import NYUV2_CLASSES, SUNRGBD_CLASSES

    if k == len(SUNRGBD_CLASSES):
        return list(SUNRGBD_CLASSES)
    if k == len(NYUV2_CLASSES):
        return list(NYUV2_CLASSES)
    return [f"class{i}" for i in range(k)]

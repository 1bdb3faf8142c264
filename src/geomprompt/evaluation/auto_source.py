"""``--depth-source auto``: the router as one more depth source of the evaluation protocols.

For the depth-failure-aware routing of this package (:mod:`geomprompt.routing`, docs/routing.md),
built on the modules of "GeomPrompt" (authors' code kja7/geomprompt, MIT). Per test image the
depth is the GT depth (no ``--corruption``), the corrupted GT depth (``--corruption NAME
--severity S``, drawn as ``broken`` draws it) or the stream's condition of that image
(``--corruption stream``); the router judges it at the image's native size and every protocol
pass of that image takes the chosen route (:class:`~geomprompt.evaluation.source.DepthFrame`).
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from torch import nn

from geomprompt import runtime
from geomprompt.evaluation.source import DepthFrame, DepthSource
from geomprompt.routing.policy import ROUTES
from geomprompt.routing.stream import Condition, apply_condition, draw_conditions

__all__ = ["STREAM", "AutoDepthSource", "build_auto_source"]

#: ``--corruption`` value that draws each image's condition from the mixed-failure stream.
STREAM = "stream"


class AutoDepthSource(DepthSource):
    """A :class:`~geomprompt.evaluation.source.DepthSource` whose route is chosen per image by a
    :class:`~geomprompt.routing.router.Router` (:meth:`frame`); :meth:`metadata` counts the
    routes taken and the health verdicts."""

    def __init__(
        self,
        segmenter: nn.Module,
        prompt: nn.Module | None,
        recovery: nn.Module | None,
        router: Any,
        *,
        corruption: str | None = None,
        severity: float | None = None,
        seed: int = 0,
        info: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            "auto", segmenter, corruption=corruption, severity=severity, seed=seed, info=info
        )
        self.geomprompt, self.recovery, self.router = prompt, recovery, router
        self.available = ("sensor",) + (("recovery",) if recovery is not None else ())
        self.available += ("geomprompt",) if prompt is not None else ()
        self.counts = dict.fromkeys(ROUTES, 0)
        self.verdicts: dict[str, int] = {}
        self._conditions: list[Condition] = []

    def _condition(self, index: int) -> Condition:
        if index >= len(self._conditions):  # the stream's draws are prefix-stable
            n = max(index + 1, 2 * len(self._conditions), 64)
            self._conditions = draw_conditions(n, self.seed)
        return self._conditions[index]

    def depth_map(self, raw: dict[str, Any]) -> np.ndarray:
        """The image's depth under its condition (``(H,W)`` uint8)."""
        from geomprompt.corruptions import corrupt, eval_rng

        depth = np.asarray(raw["depth_u8"])
        index = int(raw["index"])
        if self.corruption == STREAM:
            return apply_condition(depth, self._condition(index), index, self.seed)
        if self.corruption is not None:
            rng = eval_rng(index, runtime.eval_seed(self.seed))
            return corrupt(depth, self.corruption, float(self.severity), rng)
        return depth

    def frame(self, raw: dict[str, Any]) -> DepthFrame:
        """The image's depth under its condition and the route the router picks for it."""
        depth = self.depth_map(raw)
        decision = self.router.decide(depth, depth.shape, self.available)
        self.counts[decision.route] += 1
        verdict = decision.health.verdict
        self.verdicts[verdict] = self.verdicts.get(verdict, 0) + 1
        return DepthFrame(depth, decision.route)

    def modules(self) -> tuple[nn.Module | None, nn.Module | None]:
        return self.geomprompt, self.recovery

    def forward(self, rgb: Any, depth: Any, route: str | None = None) -> Any:
        """As :meth:`DepthSource.forward`, on ``route`` (the one :meth:`frame` returned)."""
        if route is None:
            raise ValueError("the auto source routes per image: pass the route of its frame()")
        return super().forward(rgb, depth, route)

    __call__ = forward

    def depth_view(self, rgb: Any, depth: Any, route: str | None = None) -> Any:
        if route is None:
            raise ValueError("the auto source routes per image: pass the route of its frame()")
        return super().depth_view(rgb, depth, route)

    def metadata(self) -> dict[str, Any]:
        out = super().metadata()
        out["routes"] = dict(self.counts)
        out["health_verdicts"] = dict(self.verdicts)
        return out


def _check_corruption(corruption: str | None, severity: float | None) -> None:
    from geomprompt.corruptions import list_corruptions

    if corruption is None or corruption == STREAM:
        return
    if corruption not in list_corruptions() or severity is None:
        raise ValueError(
            f"--depth-source auto takes --corruption {STREAM} (the mixed-failure stream) or "
            f"one of {', '.join(list_corruptions())} with --severity"
        )


def build_auto_source(
    segmenter: nn.Module,
    prompt_checkpoint: str | os.PathLike | nn.Module | None,
    recovery_checkpoint: str | os.PathLike | nn.Module | None,
    router: Any = None,
    corruption: str | None = None,
    severity: float | None = None,
    device: Any = "cpu",
    seed: int = 0,
) -> AutoDepthSource:
    """The ``auto`` source: both prompt modules (checked by the package's one loader) and the
    router (``router.json``, its folder, or ``None`` for the default rules); ``seed`` is the
    evaluation's ``--seed``."""
    from geomprompt.models.io import load_prompt
    from geomprompt.routing.router import load_router

    if prompt_checkpoint is None or recovery_checkpoint is None:
        missing = "--prompt-checkpoint" if prompt_checkpoint is None else "--recovery-checkpoint"
        raise ValueError(
            f"--depth-source auto routes each image to the sensor depth, Recovery or GeomPrompt: "
            f"add {missing}"
        )
    _check_corruption(corruption, severity)
    seg_name = getattr(getattr(segmenter, "model", segmenter), "model_name", None)
    gp = load_prompt(prompt_checkpoint, "geomprompt", seg_name)
    rec = load_prompt(recovery_checkpoint, "recovery", seg_name)
    info = {
        "prompt_checkpoint": gp.info["prompt_checkpoint"],
        "recovery_checkpoint": rec.info["prompt_checkpoint"],
        "router": str(router) if isinstance(router, (str, os.PathLike)) else None,
    }
    return AutoDepthSource(
        segmenter,
        gp.module.to(device).eval(),
        rec.module.to(device).eval(),
        load_router(router),
        corruption=corruption,
        severity=None if severity is None else float(severity),
        seed=seed,
        info=info,
    )

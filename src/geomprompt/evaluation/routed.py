"""Routing measured on a dataset: every route on every frame of a stream, and the router as the
``auto`` depth source of ``geomprompt eval``.

For the depth-failure-aware routing of this package (:mod:`geomprompt.routing`, docs/routing.md),
built on the modules of "GeomPrompt" (authors' code kja7/geomprompt, MIT) and this package's
evaluation protocols and metrics:

* :func:`run_routes` runs the sensor, Recovery and GeomPrompt routes on every frame of a
  mixed-failure stream (:mod:`geomprompt.routing.stream`) under a protocol and keeps each
  frame's confusion matrix per route (``fit-router`` and ``stream-eval`` sum them);
* :class:`AutoDepthSource` (``--depth-source auto``): per test image the depth is the GT depth
  (no ``--corruption``), the corrupted GT depth (``--corruption NAME --severity S``, drawn as
  ``broken`` draws it) or the stream's condition of that image (``--corruption stream``); the
  router judges it at the image's native size and every protocol pass of that image takes the
  chosen route.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from geomprompt import runtime
from geomprompt.evaluation.depth_sources import DepthSource
from geomprompt.routing.policy import ROUTES
from geomprompt.routing.stream import Condition, StreamFrames, apply_condition, draw_conditions

__all__ = [
    "STREAM",
    "AutoDepthSource",
    "build_auto_source",
    "RoutingModules",
    "load_routing",
    "run_routes",
]


class RoutingModules(NamedTuple):
    """What ``fit-router`` and ``stream-eval`` run with (:func:`load_routing`)."""

    device: torch.device
    precision: str
    segmenter: nn.Module
    prompt: nn.Module
    recovery: nn.Module
    protocol: Any


def load_routing(cfg: Any) -> RoutingModules:
    """The device, precision, frozen segmenter, GeomPrompt, GeomPrompt-Recovery (each checked by
    the package's one loader for its kind) and evaluation protocol of ``cfg``."""
    from geomprompt.evaluation.evaluate import load_frozen_segmenter
    from geomprompt.evaluation.protocols import default_protocol, make_protocol
    from geomprompt.models.io import load_prompt_checkpoint

    device = runtime.resolve_device(cfg.device)
    precision = runtime.resolve_precision(cfg.precision, device)
    if not Path(cfg.segmenter_checkpoint).exists():
        raise FileNotFoundError(
            f"--segmenter-checkpoint {cfg.segmenter_checkpoint} does not exist (an official "
            "DFormer/GeminiFusion file, one of our checkpoints, or a run folder)"
        )
    prompt = load_prompt_checkpoint(cfg.prompt_checkpoint, "geomprompt", cfg.segmenter).module
    recovery = load_prompt_checkpoint(cfg.recovery_checkpoint, "recovery", cfg.segmenter).module
    seg = load_frozen_segmenter(cfg.segmenter, cfg.segmenter_checkpoint, device)
    protocol = make_protocol(cfg.protocol or default_protocol(seg.family))
    return RoutingModules(
        device, precision, seg, prompt.to(device).eval(), recovery.to(device).eval(), protocol
    )


def _sources(seg: nn.Module, prompt: nn.Module, recovery: nn.Module) -> dict[str, Any]:
    return {
        "sensor": DepthSource("gt", seg),
        "recovery": DepthSource("recovery", seg, prompt=recovery),
        "geomprompt": DepthSource("geomprompt", seg, prompt=prompt),
    }


def run_routes(
    dataset: Any,
    segmenter: nn.Module,
    prompt: nn.Module,
    recovery: nn.Module,
    protocol: Any,
    *,
    conditions: Sequence[Condition] | None = None,
    images: Sequence[int] | None = None,
    seed: int = 0,
    burst: float = 1.0,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
    progress: bool = True,
) -> StreamFrames:
    """Run the three routes on every frame of a stream over ``dataset``.

    Args:
        dataset: an :class:`~geomprompt.data.RGBDDataset`-like dataset (raw samples).
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        prompt, recovery: the GeomPrompt and GeomPrompt-Recovery modules.
        protocol: a :class:`~geomprompt.evaluation.protocols.Protocol`.
        conditions: one per frame (default: :func:`draw_conditions` for ``images``).
        images: the dataset index of each frame (default: every image once, in order).
        seed: evaluation seed (corruption draws, per-image NMF bases, the stream).
        burst: mean run length of the conditions (when ``conditions`` is not given).
        device, precision: where and how the models run.
        progress: a progress bar.
    """
    from tqdm import tqdm

    from geomprompt.data import EvalTransform
    from geomprompt.evaluation.metrics import confusion_matrix
    from geomprompt.evaluation.protocols import predict

    dev = runtime.resolve_device(device)
    images = list(range(len(dataset))) if images is None else list(images)
    conditions = list(conditions or draw_conditions(len(images), seed, burst))
    if len(conditions) != len(images):
        raise ValueError(f"{len(conditions)} conditions for {len(images)} frames")
    base = runtime.eval_seed(seed)
    if protocol.name == "geminifusion":
        transform = EvalTransform("geminifusion", short_side=protocol.short_side or 480)
    else:
        transform = EvalTransform(protocol.name)
    sources = _sources(segmenter, prompt.to(dev).eval(), recovery.to(dev).eval())
    k = int(segmenter.num_classes)
    cms = np.zeros((len(images), len(ROUTES), k, k), np.int64)
    depths: list[np.ndarray] = []
    names: list[str] = []
    seconds = dict.fromkeys(ROUTES, 0.0)
    cached: dict[int, np.ndarray] = {}  # GeomPrompt ignores the depth: once per image
    fork = [dev] if dev.type == "cuda" else []
    for f, (index, cond) in enumerate(
        tqdm(list(zip(images, conditions)), desc="stream", disable=not progress, leave=False)
    ):
        raw = dataset[index]
        depth = apply_condition(np.asarray(raw["depth_u8"]), cond, index, seed)
        depths.append(depth)
        names.append(str(raw.get("name", index)))
        item = transform({**raw, "depth_u8": depth})
        rgb = item["rgb"][None].to(dev)
        d = item["depth"][None].to(dev)
        for r, route in enumerate(ROUTES):
            if route == "geomprompt" and index in cached:
                cms[f, r] = cached[index]
                continue
            start = time.perf_counter()
            with torch.random.fork_rng(devices=fork):
                torch.manual_seed(base + index)
                scores = predict(sources[route].forward, rgb, d, protocol, precision=precision)
            seconds[route] += time.perf_counter() - start
            cm = confusion_matrix(scores.argmax(1)[0].cpu(), item["label"], k).numpy()
            cms[f, r] = cm
            if route == "geomprompt":
                cached[index] = cm
    names_of = getattr(dataset, "class_names", None) or getattr(dataset, "classes", None)
    names_of = names_of or [str(i) for i in range(k)]
    return StreamFrames(
        conditions,
        images,
        names,
        depths,
        cms,
        [str(n) for n in names_of],
        {r: round(s, 3) for r, s in seconds.items()},
    )


#: ``--corruption`` value that draws each image's condition from the mixed-failure stream.
STREAM = "stream"


class AutoDepthSource(DepthSource):
    """A :class:`~geomprompt.evaluation.depth_sources.DepthSource` whose route is chosen per
    image by a :class:`~geomprompt.routing.router.Router`."""

    def __init__(
        self,
        segmenter: nn.Module,
        prompt: nn.Module | None,
        recovery: nn.Module | None,
        router: Any,
        *,
        corruption: str | None = None,
        severity: float | None = None,
        seed: int = 12345,
        info: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(
            "auto", segmenter, corruption=corruption, severity=severity, seed=seed, info=info
        )
        self.geomprompt, self.recovery, self.router = prompt, recovery, router
        self.available = ("sensor",) + (("recovery",) if recovery is not None else ())
        self.available += ("geomprompt",) if prompt is not None else ()
        self.route = "sensor"
        self.counts = dict.fromkeys(ROUTES, 0)
        self.verdicts: dict[str, int] = {}
        self._conditions: list[Any] = []

    def _condition(self, index: int) -> Any:
        if index >= len(self._conditions):  # the stream's draws are prefix-stable
            from geomprompt.corruptions import EVAL_SEED

            n = max(index + 1, 2 * len(self._conditions), 64)
            self._conditions = draw_conditions(n, self.seed - EVAL_SEED)
        return self._conditions[index]

    def depth_map(self, raw: dict[str, Any]) -> np.ndarray:
        """The image's depth under its condition; also picks the route its passes take."""
        from geomprompt.corruptions import EVAL_SEED, corrupt, eval_rng

        depth = np.asarray(raw["depth_u8"])
        index = int(raw["index"])
        if self.corruption == STREAM:
            depth = apply_condition(depth, self._condition(index), index, self.seed - EVAL_SEED)
        elif self.corruption is not None:
            depth = corrupt(
                depth, self.corruption, float(self.severity), eval_rng(index, self.seed)
            )
        decision = self.router.decide(depth, depth.shape, self.available)
        self.route = decision.route
        self.counts[self.route] += 1
        verdict = decision.health.verdict
        self.verdicts[verdict] = self.verdicts.get(verdict, 0) + 1
        return depth

    def _outputs(self, rgb: Tensor, depth: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        if self.route == "recovery":
            return self.recovery.forward_u8(rgb, depth)
        return self.geomprompt(rgb)

    def forward(self, rgb: Tensor, depth: Tensor | None) -> Tensor:
        """As :meth:`DepthSource.forward`, on the route :meth:`depth_map` chose."""
        seg = self.segmenter
        if self.route == "sensor":
            depth_in = seg.depth_input_from_u8(depth)
        else:
            depth_in = seg.depth_input_from_prompt(self._outputs(rgb, depth)[0])
        return seg.forward_native(seg.rgb_input(rgb), depth_in)

    __call__ = forward

    def depth_view(self, rgb: Tensor, depth: Tensor | None) -> Tensor:
        if self.route == "sensor":
            return depth.float()
        self.prompt = self.geomprompt if self.route == "geomprompt" else self.recovery
        self.name = self.route
        try:
            return super().depth_view(rgb, depth)
        finally:
            self.prompt, self.name = None, "auto"

    def metadata(self) -> dict[str, Any]:
        out = super().metadata()
        out["routes"] = dict(self.counts)
        out["health_verdicts"] = dict(self.verdicts)
        return out


def build_auto_source(
    segmenter: nn.Module,
    prompt_checkpoint: str | os.PathLike | nn.Module | None,
    recovery_checkpoint: str | os.PathLike | nn.Module | None,
    router: Any = None,
    corruption: str | None = None,
    severity: float | None = None,
    device: Any = "cpu",
    seed: int = 12345,
) -> AutoDepthSource:
    """The ``auto`` source: both prompt modules (checked by the package's one loader) and the
    router (``router.json``, its folder, or ``None`` for the default rules)."""
    from geomprompt.corruptions import list_corruptions
    from geomprompt.models.io import load_prompt_checkpoint
    from geomprompt.routing.router import load_router

    if prompt_checkpoint is None or recovery_checkpoint is None:
        missing = "--prompt-checkpoint" if prompt_checkpoint is None else "--recovery-checkpoint"
        raise ValueError(
            f"--depth-source auto routes each image to the sensor depth, Recovery or GeomPrompt: "
            f"add {missing}"
        )
    if corruption is not None and corruption != STREAM:
        if corruption not in list_corruptions() or severity is None:
            raise ValueError(
                f"--depth-source auto takes --corruption {STREAM} (the mixed-failure stream) or "
                f"one of {', '.join(list_corruptions())} with --severity"
            )
    seg_name = getattr(getattr(segmenter, "model", segmenter), "model_name", None)
    gp = load_prompt_checkpoint(prompt_checkpoint, "geomprompt", seg_name)
    rec = load_prompt_checkpoint(recovery_checkpoint, "recovery", seg_name)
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

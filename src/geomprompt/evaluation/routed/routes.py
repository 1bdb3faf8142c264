"""Every route on every frame of a stream: what ``fit-router`` and ``stream-eval`` run.

For the routing of this package (docs/routing.md), built on the modules of "GeomPrompt"
(authors' code kja7/geomprompt, MIT) and the evaluation protocols and metrics of
:mod:`geomprompt.evaluation`: :func:`run_routes` runs the sensor, Recovery and GeomPrompt
routes on every frame of a mixed-failure stream (:mod:`geomprompt.routing.stream`) under a
protocol and keeps each frame's confusion matrix per route; both commands then sum them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn

from geomprompt import runtime
from geomprompt.evaluation.routed.config import RoutingOptions
from geomprompt.routing.inference import route_logits
from geomprompt.routing.policy import ROUTES
from geomprompt.routing.stream import Condition, StreamFrames, apply_condition, draw_conditions

__all__ = [
    "RoutingModules", "frame_confusion", "load_routing", "run_routes", "start_command",
    "stream_of",
]  # fmt: skip


class RoutingModules(NamedTuple):
    """What ``fit-router`` and ``stream-eval`` run with (:func:`load_routing`)."""

    device: torch.device
    precision: str
    segmenter: nn.Module
    prompt: nn.Module
    recovery: nn.Module
    protocol: Any


def start_command(cfg: RoutingOptions, command: str) -> float:
    """Check ``cfg`` of ``command`` (its settings, ``--out``, its checkpoints) before anything is
    loaded; returns the start time (``time.time()``)."""
    from geomprompt import checks
    from geomprompt.config import check_config

    start = time.time()
    check_config(cfg)
    checks.output_folder("--out", cfg.out)
    checks.checkpoints_in_use(cfg, command)
    return start


def load_routing(cfg: RoutingOptions) -> RoutingModules:
    """The device, precision, frozen segmenter, GeomPrompt, GeomPrompt-Recovery (each checked by
    the package's one loader for its kind) and evaluation protocol of ``cfg``."""
    from geomprompt.evaluation.evaluate import load_frozen_segmenter
    from geomprompt.evaluation.protocols import default_protocol, make_protocol
    from geomprompt.models.io import load_prompt

    device = runtime.resolve_device(cfg.device)
    precision = runtime.resolve_precision(cfg.precision, device)
    if not Path(cfg.segmenter_checkpoint).exists():
        raise FileNotFoundError(
            f"--segmenter-checkpoint {cfg.segmenter_checkpoint} does not exist (an official "
            "DFormer/GeminiFusion file, one of our checkpoints, or a run folder)"
        )
    prompt = load_prompt(cfg.prompt_checkpoint, "geomprompt", cfg.segmenter).module
    recovery = load_prompt(cfg.recovery_checkpoint, "recovery", cfg.segmenter).module
    seg = load_frozen_segmenter(cfg.segmenter, cfg.segmenter_checkpoint, device)
    protocol = make_protocol(cfg.protocol or default_protocol(seg.family))
    return RoutingModules(
        device, precision, seg, prompt.to(device).eval(), recovery.to(device).eval(), protocol
    )


def stream_of(
    cfg: RoutingOptions,
    mods: RoutingModules,
    dataset: Any,
    images: Sequence[int],
    conditions: Sequence[Condition] | None = None,
) -> StreamFrames:
    """:func:`run_routes` with the modules of :func:`load_routing` and ``cfg``'s seed, burst,
    progress bar and data-loader workers."""
    return run_routes(
        dataset, mods.segmenter, mods.prompt, mods.recovery, mods.protocol,
        conditions=conditions, images=images, seed=cfg.seed, burst=cfg.burst,
        device=mods.device, precision=mods.precision, progress=cfg.progress,
        workers=cfg.workers,
    )  # fmt: skip


def frame_confusion(
    forward: Any,
    rgb: Tensor,
    depth: Tensor,
    label: Tensor,
    protocol: Any,
    seed: int,
    num_classes: int,
    precision: str = "fp32",
    fork: Sequence[torch.device] = (),
) -> np.ndarray:
    """One frame under ``protocol``, the torch RNG seeded with ``seed`` for it alone (the NMF
    bases): ``(1,3,h,w), (1,1,h,w), (h,w) -> (K,K)`` int64 confusion matrix (rows = truth)."""
    from geomprompt.evaluation.metrics import confusion_matrix
    from geomprompt.evaluation.protocols import predict

    with torch.random.fork_rng(devices=list(fork)):
        torch.manual_seed(seed)
        scores = predict(forward, rgb, depth, protocol, precision=precision)
    return confusion_matrix(scores.argmax(1)[0].cpu(), label, num_classes).numpy()


class _ConditionedFrames(torch.utils.data.Dataset):
    """Frame ``f`` of a stream: ``(image index, its (H,W) uint8 depth under the frame's
    condition, the image's name, the protocol's transform of both)``."""

    def __init__(
        self, dataset: Any, frames: list[tuple[int, Condition]], seed: int, transform: Any
    ) -> None:
        self.dataset, self.frames, self.seed, self.transform = dataset, frames, seed, transform

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, f: int) -> tuple[int, np.ndarray, str, dict[str, Any]]:
        index, cond = self.frames[f]
        raw = self.dataset[index]
        depth = apply_condition(np.asarray(raw["depth_u8"]), cond, index, self.seed)
        item = self.transform({**raw, "depth_u8": depth})
        return index, depth, str(raw.get("name", index)), item


def _as_read(frame: Any) -> Any:
    """The DataLoader's collate: the frame as its dataset returned it."""
    return frame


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
    workers: int = 0,
) -> StreamFrames:
    """Run the three routes on every frame of a stream over ``dataset``.

    Args:
        dataset: an :class:`~geomprompt.data.RGBDDataset`-like dataset (raw samples).
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        prompt, recovery: the GeomPrompt and GeomPrompt-Recovery modules.
        protocol: a :class:`~geomprompt.evaluation.protocols.Protocol`.
        conditions: one per frame (default: :func:`draw_conditions` for ``images``).
        images: the dataset index of each frame (default: every image once, in order).
        seed: the evaluation's ``--seed`` (corruption draws, per-image NMF bases, the stream).
        burst: mean run length of the conditions (when ``conditions`` is not given).
        device, precision: where and how the models run (``precision`` resolved).
        progress: a progress bar.
        workers: DataLoader processes that read and condition the frames (0: this process).
    """
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    dev = runtime.resolve_device(device)
    images = list(range(len(dataset))) if images is None else list(images)
    conditions = list(conditions or draw_conditions(len(images), seed, burst))
    if len(conditions) != len(images):
        raise ValueError(f"{len(conditions)} conditions for {len(images)} frames")
    base = runtime.eval_seed(seed)
    transform = protocol.transform()
    gp, rec = prompt.to(dev).eval(), recovery.to(dev).eval()
    k = int(segmenter.num_classes)
    cms = np.zeros((len(images), len(ROUTES), k, k), np.int64)
    depths: list[np.ndarray] = []
    names: list[str] = []
    seconds = dict.fromkeys(ROUTES, 0.0)
    cached: dict[int, np.ndarray] = {}  # GeomPrompt ignores the depth: once per image
    fork = [dev] if dev.type == "cuda" else []
    frames = _ConditionedFrames(dataset, list(zip(images, conditions)), seed, transform)
    loader = DataLoader(frames, batch_size=None, num_workers=workers, collate_fn=_as_read)
    bar = tqdm(loader, desc="stream", disable=not progress, leave=False)
    for f, (index, depth, name, item) in enumerate(bar):
        depths.append(depth)
        names.append(name)
        rgb = item["rgb"][None].to(dev)
        d = item["depth"][None].to(dev)
        for r, route in enumerate(ROUTES):
            if route == "geomprompt" and index in cached:
                cms[f, r] = cached[index]
                continue
            forward = partial(route_logits, route, segmenter, prompt=gp, recovery=rec)
            start = time.perf_counter()
            cm = frame_confusion(forward, rgb, d, item["label"], protocol, base + index, k,
                                 precision, fork)  # fmt: skip
            seconds[route] += time.perf_counter() - start
            cms[f, r] = cm
            if route == "geomprompt":
                cached[index] = cm
    names_of = getattr(dataset, "class_names", None) or getattr(dataset, "classes", None)
    names_of = names_of or [str(i) for i in range(k)]
    return StreamFrames(
        conditions, images, names, depths, cms, [str(n) for n in names_of],
        {r: round(s, 3) for r, s in seconds.items()},
    )  # fmt: skip

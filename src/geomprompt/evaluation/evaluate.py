"""Evaluate a frozen segmenter with one depth source under one protocol: the paper's numbers.

For "GeomPrompt" (CVPR 2026 workshop, sections 4.2-4.3; the authors' evaluation in kja7/geomprompt,
MIT): one confusion matrix over the split (``docs/evaluation.md``). Under ``torchrun`` every
process takes every ``world``-th image (no image twice, none padded in), the matrices and image
counts are summed, and every process returns the same result.

Each image's forward runs with the torch RNG seeded ``eval_seed(seed) + index`` (DFormer's decoder
draws random NMF bases on every call), so results do not depend on the number of processes or on
the order of images; the caller's RNG state is restored afterwards.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from geomprompt import runtime
from geomprompt.evaluation.depth_sources import DepthSource, build_depth_source
from geomprompt.evaluation.metrics import confusion_matrix, metrics_from_confusion
from geomprompt.evaluation.protocols import Protocol, default_protocol, make_protocol, predict

__all__ = [
    "EvalRequest",
    "evaluate",
    "load_frozen_segmenter",
    "run_evaluation",
    "save_examples",
    "write_result",
]


def load_frozen_segmenter(
    segmenter: str | nn.Module, checkpoint: str | os.PathLike | None, device: torch.device
) -> nn.Module:
    """A :class:`~geomprompt.models.segmenter.FrozenSegmenter` from a name + checkpoint (official
    file, our checkpoint or a run folder) or from a built model / wrapper."""
    from geomprompt.models.segmenter import FrozenSegmenter

    if isinstance(segmenter, FrozenSegmenter):
        return segmenter.to(device).eval()
    if isinstance(segmenter, nn.Module):
        return FrozenSegmenter(segmenter).to(device).eval()
    if checkpoint is None:
        raise ValueError(
            "--segmenter-checkpoint is required: an official DFormer/GeminiFusion file (see "
            "`geomprompt models --official`), one of our checkpoints or a train-segmenter run"
        )
    from geomprompt.models.official import load_segmenter_model

    return FrozenSegmenter(load_segmenter_model(segmenter, checkpoint)).to(device).eval()


def _dataset(data: Any, split: str):
    if isinstance(data, str | os.PathLike):
        from geomprompt.data import RGBDDataset

        return RGBDDataset(data, split)
    return data


def _class_names(dataset: Any) -> list[str]:
    names = getattr(dataset, "class_names", None) or getattr(dataset, "classes", None)
    if names is None:
        return [str(i) for i in range(int(dataset.num_classes))]
    return [str(n) for n in names]


def _unnormalise_rgb(rgb: Tensor) -> np.ndarray:
    from geomprompt.constants import IMAGENET_MEAN, IMAGENET_STD

    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    x = (rgb.detach().float().cpu() * std + mean).clamp(0, 1) * 255.0
    return x.round().to(torch.uint8).permute(1, 2, 0).numpy()


def _identity(x):
    return x


@dataclass
class EvalRequest:
    """What :func:`evaluate` was asked (its arguments, documented there)."""

    data: Any
    segmenter: str | nn.Module
    segmenter_checkpoint: str | os.PathLike | None = None
    depth_source: str | DepthSource = "gt"
    prompt_checkpoint: str | os.PathLike | nn.Module | None = None
    recovery_checkpoint: str | os.PathLike | nn.Module | None = None
    corruption: str | None = None
    severity: float | None = None
    protocol: str | Protocol | None = None
    split: str = "test"
    max_images: int | None = None
    device: str | torch.device = "auto"
    scales: list[float] | None = None
    flip: bool | None = None
    short_side: int | None = None
    precision: str = "auto"
    seed: int = 0
    depth_model: Any = None
    focal: float | None = None
    examples: int = 0
    label: str | None = None
    workers: int = 0
    progress: bool = True
    router: Any = None


@dataclass
class _Run:
    """An evaluation set up: the resolved device and precision, the modules and the images."""

    device: torch.device
    precision: str
    segmenter: nn.Module
    segmenter_name: str
    protocol: Protocol
    source: DepthSource
    dataset: Any
    images: list[int]
    world: int


def _protocol(req: EvalRequest, seg: nn.Module) -> Protocol:
    if isinstance(req.protocol, Protocol):
        return req.protocol
    name = req.protocol or default_protocol(seg.family)
    return make_protocol(name, req.scales, req.flip, req.short_side)


def _source(req: EvalRequest, seg: nn.Module, device: torch.device, precision: str) -> DepthSource:
    if isinstance(req.depth_source, DepthSource):
        req.depth_source.segmenter = seg
        return req.depth_source
    routed = {"router": req.router} if req.depth_source == "auto" else {}
    return build_depth_source(
        req.depth_source,
        seg,
        prompt_checkpoint=req.prompt_checkpoint,
        recovery_checkpoint=req.recovery_checkpoint,
        corruption=req.corruption,
        severity=req.severity,
        depth_model=req.depth_model,
        device=device,
        seed=req.seed,
        focal=req.focal,
        precision=precision,
        **routed,
    )


def _images(req: EvalRequest, dataset: Any, seg: nn.Module, rank: int, world: int) -> list[int]:
    """This process's image indices (every ``world``-th of the first ``max_images``)."""
    if int(dataset.num_classes) != seg.num_classes:
        raise ValueError(
            f"the segmenter predicts {seg.num_classes} classes but the dataset has "
            f"{dataset.num_classes}: use the checkpoint made for this dataset"
        )
    total = len(dataset) if req.max_images is None else min(len(dataset), int(req.max_images))
    if total < 1:
        raise ValueError(f"nothing to evaluate: {req.split} split has {len(dataset)} images")
    return list(range(rank, total, world))


def _set_up(req: EvalRequest) -> _Run:
    rank, world = runtime.rank_and_world()
    device = runtime.resolve_device(req.device)
    precision = runtime.resolve_precision(req.precision, device)
    seg = load_frozen_segmenter(req.segmenter, req.segmenter_checkpoint, device)
    seg_name = getattr(seg.model, "model_name", type(seg.model).__name__)
    protocol = _protocol(req, seg)
    source = _source(req, seg, device, precision)
    dataset = _dataset(req.data, req.split)
    images = _images(req, dataset, seg, rank, world)
    return _Run(device, precision, seg, seg_name, protocol, source, dataset, images, world)


def _example(
    transform: Any, raw: dict[str, Any], item: dict[str, Any], pred: Tensor, view: Tensor
) -> dict[str, Any]:
    """One kept example: RGB ``(H,W,3)``, GT depth, depth view, label, prediction ``(H,W)``."""
    gt = transform(raw)["depth"]
    return {
        "index": int(raw["index"]),
        "name": str(raw.get("name", raw["index"])),
        "rgb": _unnormalise_rgb(item["rgb"]),
        "gt_depth": gt[0].round().clamp(0, 255).to(torch.uint8).numpy(),
        "depth_view": view[0, 0].clamp(0, 255).round().to(torch.uint8).cpu().numpy(),
        "label": item["label"].numpy().astype(np.uint8),
        "prediction": pred.numpy().astype(np.uint8),
    }


def _confusion(run: _Run, req: EvalRequest, base_seed: int) -> tuple[Tensor, list[dict]]:
    """This process's confusion matrix ``(K,K)`` and its kept examples."""
    from tqdm import tqdm

    transform = run.protocol.transform()
    k = run.segmenter.num_classes
    cm = torch.zeros(k, k, dtype=torch.long)
    kept: list[dict[str, Any]] = []
    subset = torch.utils.data.Subset(run.dataset, run.images)
    loader = torch.utils.data.DataLoader(
        subset, batch_size=None, num_workers=req.workers, collate_fn=_identity
    )
    desc = f"eval {run.segmenter_name}/{run.source.name}"
    show = req.progress and runtime.is_main_process()
    fork_devices = [run.device] if run.device.type == "cuda" else []
    for raw in tqdm(loader, total=len(run.images), desc=desc, disable=not show, leave=False):
        index = int(raw["index"])
        frame = run.source.frame(raw)
        item = transform({**raw, "depth_u8": frame.depth} if frame.depth is not None else raw)
        rgb = item["rgb"][None].to(run.device)
        depth = item["depth"][None].to(run.device) if frame.depth is not None else None
        forward = partial(run.source.forward, route=frame.route)
        with torch.random.fork_rng(devices=fork_devices):
            torch.manual_seed(base_seed + index)
            scores = predict(forward, rgb, depth, run.protocol, precision=run.precision)
        pred = scores.argmax(1)[0].cpu()
        cm += confusion_matrix(pred, item["label"], k)
        if len(kept) < req.examples:
            with torch.random.fork_rng(devices=fork_devices):
                torch.manual_seed(base_seed + index)
                view = run.source.depth_view(rgb, depth, frame.route)
            kept.append(_example(transform, raw, item, pred, view))
    return cm, kept


def _result(req: EvalRequest, run: _Run, cm: Tensor, count: int, seconds: float) -> dict:
    metrics = metrics_from_confusion(cm, _class_names(run.dataset))
    data, checkpoint = req.data, req.segmenter_checkpoint
    result: dict[str, Any] = {
        "miou": metrics["miou"],
        "pixel_accuracy": metrics["pixel_accuracy"],
        "mean_accuracy": metrics["mean_accuracy"],
        "iou_per_class": metrics["iou_per_class"],
        "num_images": count,
        "depth_source": run.source.name,
        "segmenter": run.segmenter_name,
        "protocol": run.protocol.name,
        "corruption": run.source.corruption,
        "severity": run.source.severity,
        "miou_present": metrics["miou_present"],
        "miou_convention": metrics["miou_convention"],
        "num_pixels": metrics["num_pixels"],
        "protocol_settings": run.protocol.describe(),
        "split": req.split,
        "data": str(data) if isinstance(data, str | os.PathLike) else type(data).__name__,
        "segmenter_checkpoint": None if checkpoint is None else str(checkpoint),
        "label": req.label,
        "seed": req.seed,
        "world_size": run.world,
        "device": str(run.device),
        "precision": run.precision,
        "seconds": round(seconds, 3),
        "confusion_matrix": cm.tolist(),
    }
    for key, value in run.source.metadata().items():
        result.setdefault(key, value)
    return result


def run_evaluation(req: EvalRequest) -> dict[str, Any]:
    """:func:`evaluate` on an :class:`EvalRequest`."""
    start = time.perf_counter()
    run = _set_up(req)
    cm, kept = _confusion(run, req, runtime.eval_seed(req.seed))
    cm = runtime.all_reduce_sum(cm, run.device)
    images = torch.tensor([len(run.images)], dtype=torch.long)
    count = int(runtime.all_reduce_sum(images, run.device)[0])
    result = _result(req, run, cm, count, time.perf_counter() - start)
    if req.examples:
        result["examples"] = kept
    return result


def evaluate(
    data: Any,
    segmenter: str | nn.Module,
    segmenter_checkpoint: str | os.PathLike | None = None,
    depth_source: str | DepthSource = "gt",
    prompt_checkpoint: str | os.PathLike | nn.Module | None = None,
    corruption: str | None = None,
    severity: float | None = None,
    protocol: str | Protocol | None = None,
    split: str = "test",
    max_images: int | None = None,
    device: str | torch.device = "auto",
    *,
    recovery_checkpoint: str | os.PathLike | nn.Module | None = None,
    scales: list[float] | None = None,
    flip: bool | None = None,
    short_side: int | None = None,
    precision: str = "auto",
    seed: int = 0,
    depth_model: Any = None,
    focal: float | None = None,
    examples: int = 0,
    label: str | None = None,
    workers: int = 0,
    progress: bool = True,
    router: Any = None,
) -> dict[str, Any]:
    """Evaluate ``segmenter`` fed by ``depth_source`` on ``data``'s ``split``.

    Args:
        data: dataset root (SUN RGB-D layout) or a dataset object (``RGBDDataset``-like).
        segmenter: registered segmenter name, or a built model / ``FrozenSegmenter``.
        segmenter_checkpoint: weights for a named segmenter.
        depth_source: a name from ``DEPTH_SOURCES`` or a built :class:`DepthSource`.
        prompt_checkpoint: ``geomprompt`` / ``auto``: GeomPrompt checkpoint path or built module.
        corruption, severity: ``broken`` / ``recovery`` / ``auto``.
        protocol: ``dformer``, ``authors``, ``geminifusion``, ``single`` or a :class:`Protocol`;
            ``None`` = the segmenter family's protocol in the paper.
        split: the split file to evaluate.
        max_images: evaluate only the first N images.
        device: ``auto`` (this process's GPU when there is one, its ``LOCAL_RANK`` GPU under
            torchrun), ``cpu``, ``cuda`` or ``cuda:N``.
        recovery_checkpoint: ``recovery`` / ``auto``: GeomPrompt-Recovery checkpoint or module.
        scales, flip, short_side: protocol overrides.
        precision: ``auto`` (float16 autocast on CUDA, fp32 on a CPU), ``fp32``, ``bf16``,
            ``fp16``.
        seed: with ``base = runtime.eval_seed(seed)``: corruption seed ``base + index*10007``
            and per-image torch seed ``base + index``; 0 = the authors'.
        depth_model: the estimator's model (see :func:`build_depth_source`).
        focal: Metric3D focal length in pixels.
        examples: keep the first N images' RGB, GT depth, depth view, label and prediction
            under ``"examples"`` (numpy arrays; not JSON, see :func:`save_examples`).
        label: a free tag stored in the result (e.g. an ablation name).
        workers: DataLoader processes that read the images.
        progress: show a progress bar (first process only).
        router: ``auto``: the router from ``geomprompt fit-router`` (``None``: default rules).

    Returns:
        ``{"miou", "pixel_accuracy", "mean_accuracy", "iou_per_class", "num_images",
        "depth_source", "segmenter", "protocol", "corruption", "severity", ...}`` in percent, plus
        ``miou_present`` (the authors' averaging) and the settings used.
    """
    request = EvalRequest(
        data, segmenter, segmenter_checkpoint, depth_source, prompt_checkpoint,
        recovery_checkpoint, corruption, severity, protocol, split, max_images, device,
        scales, flip, short_side, precision, seed, depth_model, focal, examples, label,
        workers, progress, router,
    )  # fmt: skip
    return run_evaluation(request)


def save_examples(path: str | os.PathLike, examples: list[dict[str, Any]]) -> Path:
    """Write :func:`evaluate`'s ``examples`` to one ``.npz`` (keys ``<i>_<field>``), atomically."""
    from geomprompt.utils import atomic_write

    arrays: dict[str, np.ndarray] = {}
    for i, ex in enumerate(examples):
        for key, value in ex.items():
            arrays[f"{i}_{key}"] = np.asarray(value)

    def write(tmp: Path) -> None:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **arrays)

    return atomic_write(path, write)


def write_result(path: str | os.PathLike, result: dict[str, Any]) -> Path:
    """Write an :func:`evaluate` result as JSON at ``path``; its ``examples`` (if any) go to
    ``<path>.examples.npz``, named in the JSON as ``examples_file``. Both atomically."""
    from geomprompt.utils import write_json

    path = Path(path)
    examples = result.pop("examples", None)
    if examples:
        npz = path.with_suffix(".examples.npz")
        save_examples(npz, examples)
        result["examples_file"] = str(npz.resolve())
    return write_json(path, result)

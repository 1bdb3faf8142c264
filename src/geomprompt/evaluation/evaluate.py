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
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from geomprompt import runtime
from geomprompt.evaluation.depth_sources import DepthSource, build_depth_source
from geomprompt.evaluation.metrics import confusion_matrix, metrics_from_confusion
from geomprompt.evaluation.protocols import Protocol, default_protocol, make_protocol, predict

__all__ = ["evaluate", "load_frozen_segmenter", "save_examples", "write_result"]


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
    from geomprompt.models.official import load_segmenter

    return FrozenSegmenter(load_segmenter(segmenter, checkpoint)).to(device).eval()


def _dataset(data: Any, split: str):
    if isinstance(data, str | os.PathLike):
        from geomprompt.data import RGBDDataset

        return RGBDDataset(data, split)
    return data


def _transform(protocol: Protocol):
    from geomprompt.data import EvalTransform

    if protocol.name == "geminifusion":
        return EvalTransform("geminifusion", short_side=protocol.short_side or 480)
    return EvalTransform(protocol.name)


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
        prompt_checkpoint: ``geomprompt``: GeomPrompt checkpoint path or built module.
        corruption, severity: ``broken`` / ``recovery``.
        protocol: ``dformer``, ``authors``, ``geminifusion``, ``single`` or a :class:`Protocol`;
            ``None`` = the segmenter family's protocol in the paper.
        split: the split file to evaluate.
        max_images: evaluate only the first N images.
        device: ``auto`` (this process's GPU when there is one, its ``LOCAL_RANK`` GPU under
            torchrun), ``cpu``, ``cuda`` or ``cuda:N``.
        recovery_checkpoint: ``recovery``: GeomPrompt-Recovery checkpoint path or built module.
        scales, flip, short_side: protocol overrides.
        precision: ``auto`` (float16 autocast on CUDA, fp32 on a CPU), ``fp32``, ``bf16``,
            ``fp16``.
        seed: with ``base = runtime.eval_seed(seed)`` (12345 + seed): corruption seed
            ``base + index*10007`` and per-image torch seed ``base + index``; 0 = the authors'.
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
    start = time.perf_counter()
    rank, world = runtime.rank_and_world()
    dev = runtime.resolve_device(device)
    mixed = runtime.resolve_precision(precision, dev)
    base_seed = runtime.eval_seed(seed)
    name = depth_source.name if isinstance(depth_source, DepthSource) else depth_source
    if name == "recovery" and recovery_checkpoint is None and prompt_checkpoint is not None:
        import warnings

        warnings.warn(
            "evaluate(depth_source='recovery', prompt_checkpoint=...) is deprecated: pass the "
            "Recovery module as recovery_checkpoint=",
            DeprecationWarning,
            stacklevel=2,
        )
        recovery_checkpoint, prompt_checkpoint = prompt_checkpoint, None
    seg = load_frozen_segmenter(segmenter, segmenter_checkpoint, dev)
    seg_name = getattr(seg.model, "model_name", type(seg.model).__name__)
    if isinstance(protocol, Protocol):
        proto = protocol
    else:
        proto = make_protocol(protocol or default_protocol(seg.family), scales, flip, short_side)
    if isinstance(depth_source, DepthSource):
        source = depth_source
        source.segmenter = seg
    else:
        source = build_depth_source(
            depth_source,
            seg,
            prompt_checkpoint=recovery_checkpoint if name == "recovery" else prompt_checkpoint,
            **(
                {"recovery_checkpoint": recovery_checkpoint, "router": router}
                if name == "auto"
                else {}
            ),
            corruption=corruption,
            severity=severity,
            depth_model=depth_model,
            device=dev,
            seed=base_seed,
            focal=focal,
            amp=mixed == "fp16",
        )
    dataset = _dataset(data, split)
    if int(dataset.num_classes) != seg.num_classes:
        raise ValueError(
            f"the segmenter predicts {seg.num_classes} classes but the dataset has "
            f"{dataset.num_classes}: use the checkpoint made for this dataset"
        )
    total = len(dataset) if max_images is None else min(len(dataset), int(max_images))
    if total < 1:
        raise ValueError(f"nothing to evaluate: {split} split has {len(dataset)} images")
    transform = _transform(proto)
    mine = list(range(rank, total, world))
    k = seg.num_classes
    cm = torch.zeros(k, k, dtype=torch.long)
    kept: list[dict[str, Any]] = []
    loader = torch.utils.data.DataLoader(
        torch.utils.data.Subset(dataset, mine),
        batch_size=None,
        num_workers=workers,
        collate_fn=_identity,
    )
    from tqdm import tqdm

    bar = tqdm(
        loader,
        total=len(mine),
        desc=f"eval {seg_name}/{source.name}",
        disable=not progress or rank != 0,
        leave=False,
    )
    fork_devices = [dev] if dev.type == "cuda" else []
    for raw in bar:
        index = int(raw["index"])
        depth_map = source.depth_map(raw)
        item = transform({**raw, "depth_u8": depth_map} if depth_map is not None else raw)
        rgb = item["rgb"][None].to(dev)
        depth = item["depth"][None].to(dev) if depth_map is not None else None
        with torch.random.fork_rng(devices=fork_devices):
            torch.manual_seed(base_seed + index)
            scores = predict(source.forward, rgb, depth, proto, precision=mixed)
        pred = scores.argmax(1)[0].cpu()
        cm += confusion_matrix(pred, item["label"], k)
        if len(kept) < examples:
            with torch.random.fork_rng(devices=fork_devices):
                torch.manual_seed(base_seed + index)
                view = source.depth_view(rgb, depth)
            gt = transform(raw)["depth"]
            kept.append(
                {
                    "index": index,
                    "name": str(raw.get("name", index)),
                    "rgb": _unnormalise_rgb(item["rgb"]),
                    "gt_depth": gt[0].round().clamp(0, 255).to(torch.uint8).numpy(),
                    "depth_view": view[0, 0].clamp(0, 255).round().to(torch.uint8).cpu().numpy(),
                    "label": item["label"].numpy().astype(np.uint8),
                    "prediction": pred.numpy().astype(np.uint8),
                }
            )
    cm = runtime.all_reduce_sum(cm, dev)
    count = int(runtime.all_reduce_sum(torch.tensor([len(mine)], dtype=torch.long), dev)[0])
    metrics = metrics_from_confusion(cm, _class_names(dataset))
    result: dict[str, Any] = {
        "miou": metrics["miou"],
        "pixel_accuracy": metrics["pixel_accuracy"],
        "mean_accuracy": metrics["mean_accuracy"],
        "iou_per_class": metrics["iou_per_class"],
        "num_images": count,
        "depth_source": source.name,
        "segmenter": seg_name,
        "protocol": proto.name,
        "corruption": source.corruption,
        "severity": source.severity,
        "miou_present": metrics["miou_present"],
        "miou_convention": metrics["miou_convention"],
        "num_pixels": metrics["num_pixels"],
        "protocol_settings": proto.describe(),
        "split": split,
        "data": str(data) if isinstance(data, str | os.PathLike) else type(data).__name__,
        "segmenter_checkpoint": None if segmenter_checkpoint is None else str(segmenter_checkpoint),
        "label": label,
        "seed": seed,
        "world_size": world,
        "device": str(dev),
        "precision": mixed,
        "seconds": round(time.perf_counter() - start, 3),
        "confusion_matrix": cm.tolist(),
    }
    for key, value in source.metadata().items():
        result.setdefault(key, value)
    if examples:
        result["examples"] = kept
    return result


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

"""Every alternative on every frame, per depth condition: what ``geomprompt alternatives`` runs.

For each image of the split and each condition (clean, missing, each corruption at the one
severity) the frozen segmenter's three routes run once
(:func:`~geomprompt.evaluation.routed.routes.run_routes`, the conditions of one image side by
side so that GeomPrompt, which ignores the depth, runs once per image); the router's health
check of the frame's depth picks auto's route. A corrupted frame's depth is the draw
``geomprompt eval --depth-source broken`` feeds that image (:mod:`geomprompt.routing.stream`),
and the other models (modality dropout, RGB-only) are fed the very same maps
(:func:`sensor_cms`). Each cell is the mIoU of one confusion matrix summed over its frames.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path
from types import SimpleNamespace
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import nn

from geomprompt.evaluation.alternatives.config import AlternativesConfig

__all__ = ["ExtraModels", "condition_columns", "run_alternatives", "sensor_cms"]

#: Images whose conditions run in one :func:`run_routes` call (bounds the depths kept at once).
CHUNK = 16


class ExtraModels(NamedTuple):
    """The segmenters beside the frozen RGB-D one (``None``: not given)."""

    modality_dropout: nn.Module | None
    rgb_only: nn.Module | None


def condition_columns(cfg: AlternativesConfig) -> dict[str, Any]:
    """``{column: Condition}`` of the dataset's columns, in order (``sequences`` not included)."""
    from geomprompt.routing.stream import Condition

    columns: dict[str, Any] = {"clean": Condition("clean"), "missing": Condition("missing", 1.0)}
    for kind in cfg.corruptions:
        columns[f"{kind} {cfg.severity:g}"] = Condition(kind, float(cfg.severity))
    return columns


def sensor_cms(
    dataset: Any,
    segmenter: nn.Module,
    protocol: Any,
    images: Sequence[int],
    depths: Sequence[np.ndarray | None],
    *,
    seed: int = 0,
    device: torch.device | str = "cpu",
    precision: str = "fp32",
) -> np.ndarray:
    """The sensor route of ``segmenter`` fed ``depths[i]`` on image ``images[i]``, seeded as
    :func:`~geomprompt.evaluation.routed.routes.run_routes` seeds it.

    Args:
        dataset: an :class:`~geomprompt.data.RGBDDataset`-like dataset (raw samples).
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        protocol: a :class:`~geomprompt.evaluation.protocols.Protocol`.
        images: the dataset index of each frame.
        depths: each frame's ``(H,W)`` uint8 depth at the image's native size; ``None``: the
            missing-depth input (all zero).
        seed, device, precision: as :func:`run_routes` (``precision`` resolved).

    Returns:
        ``(N,K,K)`` int64, each frame's confusion matrix (rows = truth).
    """
    from geomprompt import runtime
    from geomprompt.evaluation.routed.routes import frame_confusion
    from geomprompt.routing.inference import route_logits

    dev = runtime.resolve_device(device)
    base = runtime.eval_seed(seed)
    transform = protocol.transform()
    k = int(segmenter.num_classes)
    cms = np.zeros((len(images), k, k), np.int64)
    fork = [dev] if dev.type == "cuda" else []
    forward = partial(route_logits, "sensor", segmenter)
    for f, (index, depth) in enumerate(zip(images, depths, strict=True)):
        raw = dataset[index]
        given = np.zeros_like(np.asarray(raw["depth_u8"])) if depth is None else depth
        item = transform({**raw, "depth_u8": given})
        cms[f] = frame_confusion(
            forward, item["rgb"][None].to(dev), item["depth"][None].to(dev), item["label"],
            protocol, base + index, k, precision, fork,
        )  # fmt: skip
    return cms


def _check_classes(dataset: Any, segmenter: nn.Module, where: str) -> None:
    if int(dataset.num_classes) != int(segmenter.num_classes):
        raise ValueError(
            f"the segmenter predicts {segmenter.num_classes} classes but {where} has "
            f"{dataset.num_classes}: use the checkpoints made for this dataset"
        )


def _frame_rows(stream: Any, router: Any) -> tuple[dict[str, np.ndarray], list]:
    """``({row: (N,K,K)}, health per frame)`` of the frozen segmenter's rows on a stream's
    frames (auto: the route the router's policy picks from the frame's health)."""
    from geomprompt.routing.scoring import health_of_frames, policy_routes

    health = health_of_frames(stream, router.estimators[router.estimator])
    auto = policy_routes(health, router.policy)
    cms = stream.cms
    rows = {
        "sensor": cms[:, 0],
        "recovery": cms[:, 1],
        "geomprompt": cms[:, 2],
        "auto": cms[np.arange(len(cms)), auto],
    }
    return rows, health


def data_columns(
    cfg: AlternativesConfig, mods: Any, extras: ExtraModels, router: Any
) -> tuple[dict[str, dict[str, np.ndarray]], int]:
    """``({column: {row: (K,K) summed confusion}}, images)`` over ``--data``'s split."""
    from tqdm import tqdm

    from geomprompt.data import RGBDDataset
    from geomprompt.evaluation.routed.routes import run_routes

    dataset = RGBDDataset(cfg.data, cfg.split)
    _check_classes(dataset, mods.segmenter, f"--data {cfg.data}")
    images = list(range(len(dataset)))[: cfg.max_images]
    if not images:
        raise ValueError(f"--data {cfg.data}: the {cfg.split} split has no images")
    columns = condition_columns(cfg)
    keys = list(columns)
    sums: dict[str, dict[str, np.ndarray]] = {key: {} for key in keys}
    run = dict(seed=cfg.seed, device=mods.device, precision=mods.precision)
    chunks = [images[i : i + CHUNK] for i in range(0, len(images), CHUNK)]
    for chunk in tqdm(chunks, desc="alternatives", disable=not cfg.progress, leave=False):
        frames = [(i, key) for i in chunk for key in keys]  # an image's conditions side by side
        stream = run_routes(
            dataset, mods.segmenter, mods.prompt, mods.recovery, mods.protocol,
            conditions=[columns[k] for _, k in frames], images=[i for i, _ in frames],
            progress=False, workers=cfg.workers, **run,
        )  # fmt: skip
        rows, _ = _frame_rows(stream, router)
        sensor = partial(sensor_cms, dataset, protocol=mods.protocol, **run)
        if extras.modality_dropout is not None:
            rows["modality_dropout"] = sensor(
                extras.modality_dropout, images=stream.indices, depths=stream.depths
            )
        if extras.rgb_only is not None:  # fed zeros whatever the condition: once per image
            zeros = sensor(extras.rgb_only, images=chunk, depths=[None] * len(chunk))
            rows["rgb_only"] = np.repeat(zeros, len(keys), axis=0)
        for f, (_, key) in enumerate(frames):
            for row, cms in rows.items():
                sums[key][row] = sums[key].get(row, 0) + cms[f]
    for key in keys:  # the missing-depth input whatever the sensor gives
        sums[key]["zeros"] = sums["missing"]["sensor"]
    return sums, len(images)


def stream_options(cfg: AlternativesConfig) -> SimpleNamespace:
    """What :func:`~geomprompt.evaluation.routed.sequences.sequence_stream` reads of a
    ``stream-eval`` config, from ``cfg`` (the sequences carry their own conditions: no burst)."""
    return SimpleNamespace(
        split=cfg.split, max_images=cfg.max_images, seed=cfg.seed, burst=1.0,
        progress=cfg.progress, workers=cfg.workers,
    )  # fmt: skip


def sequences_column(
    cfg: AlternativesConfig, mods: Any, extras: ExtraModels, router: Any
) -> tuple[dict[str, np.ndarray], int]:
    """``({row: (K,K) summed confusion}, frames)`` over the ``--sequences`` folder's split, each
    frame with the depth its stream carried (dropped: none)."""
    from geomprompt.data import RGBDDataset
    from geomprompt.evaluation.alternatives.hold import held_depths, judged_ok
    from geomprompt.evaluation.routed.sequences import (
        read_sequences,
        sequence_frames,
        sequence_stream,
    )

    root = str(cfg.sequences)
    frames = sequence_frames(read_sequences(root), cfg.split, root)
    dataset = RGBDDataset(root, cfg.split)
    _check_classes(dataset, mods.segmenter, f"--sequences {root}")
    stream = sequence_stream(stream_options(cfg), mods, root, frames)
    n = len(stream.cms)
    rows, health = _frame_rows(stream, router)
    sequence = [k for k, _ in frames[:n]]
    sensor = partial(
        sensor_cms, dataset, protocol=mods.protocol, images=stream.indices, seed=cfg.seed,
        device=mods.device, precision=mods.precision,
    )  # fmt: skip
    held = held_depths(stream.depths, judged_ok(health), sequence)
    rows["hold"] = sensor(mods.segmenter, depths=held)
    rows["zeros"] = sensor(mods.segmenter, depths=[None] * n)
    if extras.modality_dropout is not None:
        rows["modality_dropout"] = sensor(extras.modality_dropout, depths=stream.depths)
    if extras.rgb_only is not None:
        rows["rgb_only"] = sensor(extras.rgb_only, depths=[None] * n)
    return {row: cms.sum(0) for row, cms in rows.items()}, n


def _extra_models(cfg: AlternativesConfig, mods: Any) -> ExtraModels:
    from geomprompt.evaluation.evaluate import load_frozen_segmenter

    out = {}
    for name, path in (
        ("modality_dropout", cfg.dropout_checkpoint),
        ("rgb_only", cfg.rgb_only_checkpoint),
    ):
        out[name] = (
            None if path is None else load_frozen_segmenter(cfg.segmenter, path, mods.device)
        )
    return ExtraModels(**out)


def run_alternatives(cfg: AlternativesConfig) -> dict[str, Any]:
    """Measure every alternative ``cfg`` gives; writes ``OUT/alternatives.json``,
    ``OUT/alternatives.md`` and ``OUT/config.yaml``; returns ``alternatives.json``'s content:
    ``{"segmenter", "conditions", "rows", "router_chosen", "frames", "severity", "seconds", ...}``
    (each row ``{"key", "label", "miou": {column: float | None}, "extra_parameters",
    "extra_memory_mib", "extra_training", "changes_deployed_model"}``)."""
    from geomprompt.config import write_config
    from geomprompt.evaluation.alternatives.checks import start_alternatives
    from geomprompt.evaluation.alternatives.table import alternatives_markdown, build_rows
    from geomprompt.evaluation.routed.routes import load_routing
    from geomprompt.routing.router import load_router
    from geomprompt.utils import write_json

    start = time.time()
    start_alternatives(cfg)
    router = load_router(cfg.router)
    mods = load_routing(cfg)
    extras = _extra_models(cfg, mods)
    sums, n = data_columns(cfg, mods, extras, router)
    frames = dict.fromkeys(sums, n)
    if cfg.sequences is not None:
        sums["sequences"], frames["sequences"] = sequences_column(cfg, mods, extras, router)
    result: dict[str, Any] = {
        "segmenter": cfg.segmenter,
        "data": str(cfg.data),
        "split": cfg.split,
        "sequences": None if cfg.sequences is None else str(cfg.sequences),
        "protocol": mods.protocol.name,
        "conditions": list(sums),
        "rows": build_rows(cfg, mods, extras, sums),
        "router": str(cfg.router) if cfg.router else "default rules (no --router)",
        "router_chosen": router.chosen,
        "frames": frames,
        "severity": cfg.severity,
        "seed": cfg.seed,
        "seconds": round(time.time() - start, 1),
    }
    out = Path(cfg.out)
    write_json(out / "alternatives.json", result)
    write_text(out / "alternatives.md", alternatives_markdown(result) + "\n")
    write_config(cfg, out / "config.yaml")
    return result


def write_text(path: Path, text: str) -> Path:
    """Write ``text`` at ``path`` atomically."""
    from geomprompt.utils import atomic_write

    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))

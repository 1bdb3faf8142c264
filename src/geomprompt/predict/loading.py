"""What :meth:`Pipeline.from_checkpoints <geomprompt.predict.Pipeline.from_checkpoints>` loads
(the frozen segmenter, the prompt modules, their class names) and records (``pipe.info``)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torch import nn

__all__ = ["describe", "load_modules"]

Checkpoint = str | os.PathLike | nn.Module | None


def load_modules(
    segmenter: str,
    segmenter_checkpoint: str | os.PathLike,
    prompt_checkpoint: Checkpoint = None,
    recovery_checkpoint: Checkpoint = None,
) -> tuple[nn.Module, nn.Module | None, nn.Module | None, list[str] | None]:
    """``(frozen segmenter, GeomPrompt or None, Recovery or None, class names or None)``.

    The class names come from the first checkpoint that lists them (prompt, Recovery,
    segmenter); a list of another length than the segmenter's classes is an error.
    """
    from geomprompt.models.io import load_prompt
    from geomprompt.models.official import load_segmenter_model
    from geomprompt.models.segmenter import FrozenSegmenter

    if not Path(segmenter_checkpoint).exists():
        raise FileNotFoundError(
            f"--segmenter-checkpoint {segmenter_checkpoint} does not exist (an official "
            "DFormer/GeminiFusion file, one of our checkpoints, or a run folder)"
        )
    from types import SimpleNamespace

    from geomprompt.models.fingerprint import check_segmenter_weights

    check_segmenter_weights(SimpleNamespace(segmenter_checkpoint=segmenter_checkpoint,
                                            prompt_checkpoint=prompt_checkpoint,
                                            recovery_checkpoint=recovery_checkpoint))  # fmt: skip
    loaded = {}
    for method, path in (("geomprompt", prompt_checkpoint), ("recovery", recovery_checkpoint)):
        if path is not None:
            loaded[method] = load_prompt(path, method, segmenter)
    seg = FrozenSegmenter(load_segmenter_model(segmenter, segmenter_checkpoint))
    configs = [c.config for c in loaded.values()] + [_config_of(segmenter_checkpoint)]
    names = next((c["class_names"] for c in configs if c.get("class_names")), None)
    if names is not None and len(names) != seg.num_classes:
        raise ValueError(
            f"the prompt checkpoint lists {len(names)} classes but {segmenter_checkpoint} "
            f"predicts {seg.num_classes}: they were not trained together"
        )
    prompt = loaded["geomprompt"].module if "geomprompt" in loaded else None
    recovery = loaded["recovery"].module if "recovery" in loaded else None
    return seg, prompt, recovery, names


def describe(
    pipe: Any,
    segmenter: str,
    segmenter_checkpoint: str | os.PathLike,
    prompt_checkpoint: Checkpoint,
    recovery_checkpoint: Checkpoint,
    router: Any,
) -> dict[str, Any]:
    """``pipe.info``: what the pipeline was built from and how it runs (JSON-ready)."""
    info = {
        "segmenter": segmenter,
        "segmenter_checkpoint": str(segmenter_checkpoint),
        "prompt_checkpoint": _where(prompt_checkpoint),
        "recovery_checkpoint": _where(recovery_checkpoint),
        "device": str(pipe.device),
        "precision": pipe.precision,
        "seed": pipe.seed,
        "backend": pipe.backend,
    }
    if pipe.route is not None:
        info["route"] = pipe.route
        info["router"] = (
            str(router) if isinstance(router, (str, os.PathLike)) else
            "default rules" if router is None else "a Router object"
        )  # fmt: skip
    return info


def _where(path: Checkpoint) -> str | None:
    return None if path is None or isinstance(path, nn.Module) else str(path)


def _config_of(path: str | os.PathLike | None) -> dict[str, Any]:
    from geomprompt.models.io import is_geomprompt_checkpoint, read_config

    if path is None or not is_geomprompt_checkpoint(path):
        return {}
    return read_config(path)

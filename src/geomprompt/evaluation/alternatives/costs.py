"""What each alternative costs beside the frozen RGB-D segmenter: the parameters it adds (and
their fp32 weights), the training it took and whether it replaces the deployed model."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from torch import nn

__all__ = ["fp32_mib", "parameter_count", "router_fit_seconds", "run_training", "sum_training"]


def parameter_count(module: nn.Module | None) -> int:
    """The number of parameters of ``module`` (0 for ``None``)."""
    return 0 if module is None else int(sum(p.numel() for p in module.parameters()))


def fp32_mib(parameters: int) -> float:
    """Mebibytes that ``parameters`` weights take at fp32."""
    return round(4.0 * parameters / 2**20, 2)


def _read(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None
    return data if isinstance(data, dict) else None


def run_training(checkpoint: str | os.PathLike | None) -> dict[str, Any] | None:
    """``{"steps", "seconds"}`` from the ``summary.json`` of the training run ``checkpoint`` is
    (or whose ``best/`` / ``last/`` it is); ``None`` when there is none (an official file, a
    checkpoint copied out of its run)."""
    from geomprompt.models.io import RUN_CHECKPOINTS

    if checkpoint is None:
        return None
    p = Path(checkpoint)
    if p.is_file():
        p = p.parent
    candidates = [p / "summary.json"]
    if p.name in RUN_CHECKPOINTS:
        candidates.append(p.parent / "summary.json")
    for candidate in candidates:
        summary = _read(candidate)
        if summary is not None and "steps" in summary and "seconds" in summary:
            return {"steps": int(summary["steps"]), "seconds": round(float(summary["seconds"]), 1)}
    return None


def router_fit_seconds(router: str | os.PathLike | None) -> float | None:
    """The time ``geomprompt fit-router`` took (its ``fit.json``), ``None`` when unknown (no
    ``--router``: the default rules need no fitting, 0)."""
    if router is None:
        return 0.0
    p = Path(router)
    fit = _read((p if p.is_dir() else p.parent) / "fit.json")
    if fit is None or "seconds" not in fit:
        return None
    return round(float(fit["seconds"]), 1)


def sum_training(*parts: dict[str, Any] | None) -> dict[str, Any] | None:
    """The steps and seconds of several trainings together; ``None`` when one is unknown."""
    if any(p is None for p in parts):
        return None
    return {
        "steps": int(sum(p["steps"] for p in parts)),  # type: ignore[index]
        "seconds": round(float(sum(p["seconds"] for p in parts)), 1),  # type: ignore[index]
    }

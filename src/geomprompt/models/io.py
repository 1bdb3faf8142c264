"""Our own checkpoint format: ``model.safetensors`` + ``config.json`` in one folder.

``config.json`` holds ``{"format": "geomprompt", "version": 1, "model": <registered name>,
"kwargs": {...}}`` plus free metadata (training run, metrics). A training run folder is accepted
wherever a checkpoint is asked for: its ``best/`` checkpoint is used (else ``last/``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from geomprompt.models.registry import create_model
from geomprompt.utils import atomic_write, write_json

WEIGHTS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"
FORMAT = "geomprompt"


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the model asked for."""


def save_pretrained(model: nn.Module, directory: str | os.PathLike, **metadata: Any) -> Path:
    """Save ``model`` (built by ``create_model``) to ``directory``, atomically per file."""
    name = getattr(model, "model_name", None)
    if name is None:
        raise ValueError("save_pretrained needs a model built with geomprompt.models.create_model")
    directory = Path(directory)
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    atomic_write(directory / WEIGHTS_NAME, lambda p: save_file(state, str(p)))
    config = {"format": FORMAT, "version": 1, "model": name, "kwargs": model.model_kwargs}
    config.update(metadata)
    write_json(directory / CONFIG_NAME, config)
    return directory


def resolve_checkpoint_dir(path: str | os.PathLike) -> Path:
    """A checkpoint folder, its ``model.safetensors``, or a run folder -> the checkpoint folder."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.is_file():
        if path.suffix != ".safetensors":
            raise CheckpointError(
                f"{path} is not a geomprompt checkpoint (expected a folder with {CONFIG_NAME} and "
                f"{WEIGHTS_NAME}, or a training run folder)"
            )
        path = path.parent
    for candidate in (path, path / "best", path / "last"):
        if (candidate / CONFIG_NAME).is_file() and (candidate / WEIGHTS_NAME).is_file():
            return candidate
    raise CheckpointError(
        f"{path} holds no checkpoint: expected {CONFIG_NAME} + {WEIGHTS_NAME} there, or a run folder "
        "with best/ or last/ (written by `geomprompt train` / `train-segmenter`)"
    )


def is_geomprompt_checkpoint(path: str | os.PathLike) -> bool:
    """Whether ``path`` resolves to one of our checkpoints (not an official ``.pth``)."""
    try:
        resolve_checkpoint_dir(path)
    except CheckpointError:
        return False
    return True


def read_config(path: str | os.PathLike) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint (folder, weights file or run folder)."""
    directory = resolve_checkpoint_dir(path)
    try:
        config = json.loads((directory / CONFIG_NAME).read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{directory / CONFIG_NAME} is not valid JSON: {err}") from None
    if config.get("format") != FORMAT or "model" not in config:
        raise CheckpointError(f"{directory / CONFIG_NAME} is not a geomprompt checkpoint config")
    return config


def from_pretrained(
    path: str | os.PathLike, expected_model: str | None = None, **overrides: Any
) -> nn.Module:
    """Rebuild and load a model saved by :func:`save_pretrained` (strict).

    Args:
        path: checkpoint folder, its weights file, or a training run folder.
        expected_model: raise a clear error if the checkpoint holds another model.
        **overrides: constructor arguments to change (e.g. ``image_size``).
    """
    directory = resolve_checkpoint_dir(path)
    config = read_config(directory)
    name = config["model"]
    if expected_model is not None and name != expected_model:
        raise CheckpointError(
            f"{directory} holds a {name} checkpoint, but {expected_model} was asked for: pass "
            f"--segmenter {name} or a checkpoint made for {expected_model}"
        )
    kwargs = {**config.get("kwargs", {}), **overrides}
    model = create_model(name, **kwargs)
    try:
        state = load_file(str(directory / WEIGHTS_NAME))
    except Exception as err:  # safetensors raises several types for damaged files
        raise CheckpointError(f"cannot read {directory / WEIGHTS_NAME}: {err}") from None
    missing, unexpected = _diff(model, state)
    if missing or unexpected:
        raise CheckpointError(
            f"{directory} does not fit {name}{kwargs}: missing {missing[:8]}, unexpected "
            f"{unexpected[:8]}"
        )
    model.load_state_dict(state, strict=True)
    return model


def _diff(model: nn.Module, state: dict[str, torch.Tensor]) -> tuple[list[str], list[str]]:
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = [k for k in set(own) & set(state) if own[k].shape != state[k].shape]
    return missing + [f"{k} (shape)" for k in sorted(shapes)], unexpected

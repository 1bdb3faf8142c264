"""The authors' own prompt checkpoints: ``.pth`` files saved by ``torch.save`` in
``kja7/geomprompt``, loaded strictly into this package's modules.

The state-dict names of :mod:`geomprompt.models.geomprompt` are the released ones
(docs/prompt_modules.md), so a file loads as it is; what our ``config.json`` would record is
read from its keys instead: the method (a ``depth_encoder`` means GeomPrompt-Recovery), the ViT
(``encoder.pos_embed``'s width, ``encoder.patch_embed.proj``'s patch size and the token grid
the encoder was built for) and ``residual_scale`` (a buffer); the rest is the released
architecture.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = ["AUTHORS_SUFFIXES", "is_authors_file", "load_authors_prompt", "prompt_kwargs_of"]

#: The file names ``torch.save`` checkpoints carry (``x.pth``, ``x.pth.tar``, ``x.pt``).
AUTHORS_SUFFIXES: tuple[str, ...] = (".pth", ".pt", ".tar")
#: timm ViTs at patch 16, by token width.
_VITS = {192: "vit_tiny_patch16_224", 384: "vit_small_patch16_224", 768: "vit_base_patch16_224"}


def is_authors_file(path: str | os.PathLike) -> bool:
    """Whether ``path`` is a file named as a ``torch.save`` checkpoint (not one of our folders)."""
    path = Path(path)
    return path.is_file() and path.suffix in AUTHORS_SUFFIXES


def prompt_kwargs_of(state: dict[str, torch.Tensor], where: str) -> tuple[str, dict[str, Any]]:
    """``(method, create_model kwargs)`` a prompt state dict stands for, read from its keys.

    Raises:
        CheckpointError: the state dict is not a GeomPrompt / Recovery module's.
    """
    from geomprompt.models.io import CheckpointError

    pos, patch = state.get("encoder.pos_embed"), state.get("encoder.patch_embed.proj.weight")
    if pos is None or patch is None or "decoder.conv3.weight" not in state:
        raise CheckpointError(
            f"{where} holds no GeomPrompt module (no encoder.pos_embed, "
            "encoder.patch_embed.proj.weight, decoder.conv3.weight): a segmenter's file goes "
            "to --segmenter-checkpoint"
        )
    width, size = int(pos.shape[-1]), int(patch.shape[-1])
    prefix = sum(k in state for k in ("encoder.cls_token", "encoder.dist_token"))
    if "encoder.reg_token" in state:
        prefix += int(state["encoder.reg_token"].shape[1])
    grid = math.isqrt(int(pos.shape[1]) - prefix)
    if width not in _VITS or size != 16 or grid * grid != int(pos.shape[1]) - prefix:
        raise CheckpointError(
            f"{where}: a ViT of width {width}, patch {size} and {int(pos.shape[1])} position "
            f"tokens is not one this package builds (widths {sorted(_VITS)}, patch 16, a square "
            "grid)"
        )
    method = "recovery" if any(k.startswith("depth_encoder.") for k in state) else "geomprompt"
    kwargs: dict[str, Any] = {
        "encoder": _VITS[width],
        "image_size": grid * size,
        "dynamic_img_size": True,
    }
    if "residual_scale" in state:
        kwargs["residual_scale"] = float(state["residual_scale"])
    return method, kwargs


def load_authors_prompt(path: str | os.PathLike) -> tuple[nn.Module, str, dict[str, Any]]:
    """The authors' prompt checkpoint ``path`` as ``(module in eval mode, method, kwargs)``.

    The file is read as official files are (a bare state dict or one under ``model`` /
    ``state_dict``, ``module.`` stripped) and loaded strictly.

    Raises:
        CheckpointError: unreadable, not a prompt module, or keys that do not fit.
    """
    from geomprompt.constants import PROMPT_METHODS
    from geomprompt.models.io import load_exactly
    from geomprompt.models.official import read_official_state_dict
    from geomprompt.models.registry import create_model

    state = read_official_state_dict(path)
    method, kwargs = prompt_kwargs_of(state, str(path))
    model = create_model(PROMPT_METHODS[method], **kwargs)
    load_exactly(model, state, str(path), f"{PROMPT_METHODS[method]}{kwargs}")
    return model.eval(), method, kwargs

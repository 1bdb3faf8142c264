"""A plain-dict model registry (timm's ``@register_model`` idea without the framework).

Every builder is ``fn(pretrained: bool = False, **kwargs) -> nn.Module``. ``create_model`` records
the name and keyword arguments on the module (``model.model_name``, ``model.model_kwargs``) so that
our own checkpoints can rebuild it (see :mod:`geomprompt.models.io`).
"""

from __future__ import annotations

import numbers
from collections.abc import Callable
from typing import Any

from torch import nn

_MODELS: dict[str, Callable[..., nn.Module]] = {}


def register_model(fn: Callable[..., nn.Module]) -> Callable[..., nn.Module]:
    """Register ``fn`` under its own name."""
    name = fn.__name__
    if name in _MODELS:
        raise ValueError(f"model {name!r} is registered twice")
    _MODELS[name] = fn
    return fn


def _ensure_builtin_models() -> None:
    # Imported lazily so that ``import geomprompt.models.registry`` stays light.
    from geomprompt.models import dformer, dformerv2, geminifusion, geomprompt  # noqa: F401


def list_models(pattern: str = "") -> list[str]:
    """Names of the registered models containing ``pattern``, sorted."""
    _ensure_builtin_models()
    return sorted(n for n in _MODELS if pattern in n)


def create_model(name: str, pretrained: bool = False, **kwargs: Any) -> nn.Module:
    """Build a registered model.

    Args:
        name: a name from :func:`list_models`, e.g. ``"dformer_base"``.
        pretrained: load released weights. Nothing is ever downloaded: segmenters need an official
            file (see :func:`geomprompt.models.official.load_official_checkpoint`), prompt modules
            take timm weights only when they are already in the local cache.
        **kwargs: the builder's options, e.g. ``num_classes=37``.
    """
    _ensure_builtin_models()
    if name not in _MODELS:
        import difflib

        close = difflib.get_close_matches(name, _MODELS, n=3)
        hint = f" Did you mean {', '.join(close)}?" if close else ""
        raise ValueError(
            f"unknown model {name!r}.{hint} Registered models: {', '.join(sorted(_MODELS))}"
        )
    classes = kwargs.get("num_classes", 1)
    if isinstance(classes, bool) or not isinstance(classes, numbers.Integral) or classes < 1:
        raise ValueError(
            f"create_model({name!r}, num_classes={classes!r}): expected a whole number of "
            "classes >= 1, the classes the segmenter labels (e.g. 37 for SUN RGB-D)"
        )
    model = _MODELS[name](pretrained=pretrained, **kwargs)
    model.model_name = name
    # Where the initial weights came from is not part of the architecture: not recorded.
    model.model_kwargs = {k: v for k, v in kwargs.items() if k != "pretrained_file"}
    return model


def model_family(name: str) -> str:
    """``"dformer"``, ``"dformerv2"``, ``"geminifusion"`` or ``"geomprompt"`` for a registered
    name."""
    for family in ("dformerv2", "dformer", "geminifusion", "geomprompt"):  # longest prefix first
        if name.startswith(f"{family}_"):
            return family
    raise ValueError(f"model {name!r} belongs to no known family")

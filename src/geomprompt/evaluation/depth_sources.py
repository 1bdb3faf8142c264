"""Every depth source of the paper, and :func:`build_depth_source` that makes one.

For "GeomPrompt" (authors' code kja7/geomprompt, MIT; docs/evaluation.md). What a source does
per test image is :class:`~geomprompt.evaluation.source.DepthSource`'s; ``auto`` is
:class:`~geomprompt.evaluation.auto_source.AutoDepthSource`.

Sources: ``gt``; ``zeros`` (RGB only: depth 0 before normalisation, as the paper); ``broken``
(the corrupted depth itself); ``geomprompt``; ``recovery`` (GeomPrompt-Recovery on the corrupted
depth); ``da2``, ``da2-metric-indoor`` (Depth Anything V2); ``metric3d`` (Metric3Dv2 ViT-S, ONNX);
``luminance``, ``canny``, ``laplacian``, ``scharr`` (handcrafted controls).
"""

from __future__ import annotations

import os
from typing import Any

import torch
from torch import nn

from geomprompt.baselines.handcrafted import HandcraftedParams
from geomprompt.baselines.sources import SOURCES
from geomprompt.constants import PROMPT_FLAGS
from geomprompt.evaluation.auto_source import STREAM, build_auto_source
from geomprompt.evaluation.source import DepthFrame, DepthSource

__all__ = [
    "CORRUPTED_SOURCES",
    "DEPTH_SOURCES",
    "ROUTED_SOURCES",
    "PROMPT_SOURCES",
    "DepthFrame",
    "DepthSource",
    "build_depth_source",
    "check_source_arguments",
]

#: Every ``--depth-source``, with a one-line description (from the registry,
#: :mod:`geomprompt.baselines.sources`).
DEPTH_SOURCES: dict[str, str] = {s.name: s.description for s in SOURCES}
#: Sources beyond the paper's that ``--depth-source`` also takes: ``auto``
#: (:mod:`geomprompt.evaluation.auto_source`): per image, the router picks the depth as it is,
#: Recovery or GeomPrompt (needs both checkpoints; ``--router``; ``--corruption stream``).
ROUTED_SOURCES: dict[str, str] = {
    "auto": "per image, the router judges the depth and picks it as is, Recovery or GeomPrompt "
    f"(--prompt-checkpoint, --recovery-checkpoint, --router; --corruption NAME|{STREAM})"
}
PROMPT_SOURCES = ("geomprompt", "recovery")
CORRUPTED_SOURCES = ("broken", "recovery")


def _load_prompt(
    prompt: str | os.PathLike | nn.Module, source: str, segmenter_name: str | None
) -> tuple[nn.Module, dict[str, Any]]:
    """The prompt module of ``source`` (``geomprompt`` / ``recovery``) and its info, through
    :func:`geomprompt.models.io.load_prompt` (method and segmenter checked there;
    a checkpoint of the other method also gets the ``--depth-source`` to use it with).

    Returns:
        ``(module in eval mode, info)`` where ``info`` has ``prompt_checkpoint``,
        ``prompt_variant`` and ``prompt_options``.
    """
    from geomprompt.models.io import PromptMethodError, load_prompt

    try:
        ckpt = load_prompt(prompt, source, segmenter_name)
    except PromptMethodError as err:
        raise PromptMethodError(
            f"{err}, or use --depth-source {err.found} with it", err.found, err.wanted
        ) from None
    return ckpt.module, ckpt.info


def check_source_arguments(
    name: str, corruption: str | None, severity: float | None, prompt: Any, recovery: Any
) -> None:
    """The flags ``name`` takes and needs: a ``ValueError`` naming the one to add or drop."""
    from geomprompt.corruptions import list_corruptions

    if name not in DEPTH_SOURCES:
        raise ValueError(f"unknown depth source {name!r}; choose one of {', '.join(DEPTH_SOURCES)}")
    if name in CORRUPTED_SOURCES:
        if corruption is None or severity is None:
            raise ValueError(
                f"--depth-source {name} needs --corruption and --severity (corruptions: "
                f"{', '.join(list_corruptions())}; severity in [0, 1])"
            )
        if corruption not in list_corruptions():
            raise ValueError(
                f"unknown corruption {corruption!r}; choose one of {', '.join(list_corruptions())}"
            )
    elif corruption is not None or severity is not None:
        given = "--corruption" if corruption is not None else "--severity"
        raise ValueError(
            f"{given} applies to the broken and recovery sources only, not {name}: drop it, or "
            "use --depth-source broken to evaluate the corrupted depth itself"
        )
    for flag, given in (("--prompt-checkpoint", prompt), ("--recovery-checkpoint", recovery)):
        if given is not None and name not in PROMPT_SOURCES:
            raise ValueError(
                f"{flag} is only used by the geomprompt / recovery sources, not {name}"
            )
    if name == "geomprompt" and recovery is not None:
        raise ValueError(
            "--recovery-checkpoint is for --depth-source recovery; --depth-source geomprompt "
            "takes --prompt-checkpoint"
        )
    if name == "recovery" and prompt is not None:
        raise ValueError(
            "--prompt-checkpoint is for --depth-source geomprompt; --depth-source recovery "
            "takes --recovery-checkpoint"
        )
    checkpoint = prompt if name == "geomprompt" else recovery
    if name in PROMPT_SOURCES and checkpoint is None:
        raise ValueError(
            f"--depth-source {name} needs {PROMPT_FLAGS[name]} (a folder written by "
            f"`geomprompt train --method {name}`, or its run folder)"
        )


def _estimator(
    name: str,
    depth_model: Any,
    device: str | torch.device,
    da2_input_size: int,
    focal: float | None,
    precision: str,
) -> Any:
    """The depth estimator of ``da2*`` / ``metric3d`` (``None`` for the other sources)."""
    if name in ("da2", "da2-metric-indoor"):
        from geomprompt.baselines.depth_anything import DepthAnythingV2

        kind = "metric" if name == "da2-metric-indoor" else "relative"
        return DepthAnythingV2(
            depth_model,
            name=name,
            kind=kind,
            device=device,
            input_size=da2_input_size,
            fp16=precision == "fp16",
        )
    if name == "metric3d":
        from geomprompt.baselines.metric3d import DEFAULT_FOCAL, Metric3DOnnx

        return Metric3DOnnx(
            depth_model, device=str(device), focal=DEFAULT_FOCAL if focal is None else focal
        )
    return None


def build_depth_source(
    name: str,
    segmenter: nn.Module,
    *,
    prompt_checkpoint: str | os.PathLike | nn.Module | None = None,
    recovery_checkpoint: str | os.PathLike | nn.Module | None = None,
    corruption: str | None = None,
    severity: float | None = None,
    depth_model: Any = None,
    device: str | torch.device = "cpu",
    seed: int = 0,
    handcrafted: HandcraftedParams | None = None,
    da2_input_size: int = 518,
    focal: float | None = None,
    precision: str = "fp16",
    router: Any = None,
) -> DepthSource:
    """Build the depth source ``name`` (one of :data:`DEPTH_SOURCES`, or ``auto``) for a frozen
    segmenter.

    Args:
        name: the source.
        segmenter: a :class:`~geomprompt.models.segmenter.FrozenSegmenter`.
        prompt_checkpoint: ``geomprompt`` / ``auto``: the GeomPrompt checkpoint path or built
            module (checked by :func:`geomprompt.models.io.load_prompt`).
        recovery_checkpoint: ``recovery`` / ``auto``: the GeomPrompt-Recovery checkpoint or module.
        corruption, severity: ``broken`` / ``recovery``: which corruption, how strong.
        depth_model: ``da2*``: a local folder, cached HF id or built ``transformers`` model;
            ``metric3d``: the ONNX file (or folder); ``None`` looks in the HF cache.
        device: where the prompt module / estimator runs.
        seed: the evaluation's ``--seed`` (image ``i``'s corruption draws from
            ``eval_rng(i, runtime.eval_seed(seed))``).
        handcrafted: operator settings of the handcrafted controls.
        da2_input_size: Depth Anything V2's resize target (518).
        focal: Metric3D focal length in pixels (default: the Kinect's 518.86).
        precision: the resolved precision (:func:`geomprompt.runtime.resolve_precision`);
            ``fp16``: Depth Anything autocasts to float16 on CUDA.
        router: ``auto``: the router (``router.json``, its folder, or ``None``: default rules).
    """
    if name == "auto":
        return build_auto_source(
            segmenter, prompt_checkpoint, recovery_checkpoint, router, corruption, severity,
            device, seed,
        )  # fmt: skip
    check_source_arguments(name, corruption, severity, prompt_checkpoint, recovery_checkpoint)
    prompt, info = None, {}
    if name in PROMPT_SOURCES:
        checkpoint = prompt_checkpoint if name == "geomprompt" else recovery_checkpoint
        seg_name = getattr(getattr(segmenter, "model", segmenter), "model_name", None)
        prompt, info = _load_prompt(checkpoint, name, seg_name)
        prompt = prompt.to(device)
    return DepthSource(
        name,
        segmenter,
        prompt=prompt,
        estimator=_estimator(name, depth_model, device, da2_input_size, focal, precision),
        corruption=corruption,
        severity=None if severity is None else float(severity),
        seed=seed,
        handcrafted=handcrafted,
        info=info,
    )

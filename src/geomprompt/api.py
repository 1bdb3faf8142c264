"""The Python front door: what ``import geomprompt as gp`` offers beside the model classes.

Each function here is the library call behind one command, with the command's flags as keyword
arguments (``train_segmenter(..., batch_size=8)`` is ``--batch-size 8``): the same config
dataclass checks them, so a wrong value gets the same message as on the command line.

    import geomprompt as gp

    seg = gp.load_segmenter("dformer_base", "SUNRGBD_DFormer_Base.pth")   # a FrozenSegmenter
    prompt = gp.load_prompt("runs/gp")                                    # method read from the file
    pipe = gp.Pipeline.from_checkpoints(segmenter_checkpoint="runs/seg", prompt_checkpoint="runs/gp")
    result = pipe(rgb)                        # no depth: GeomPrompt's prompt feeds the segmenter
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

__all__ = ["load_segmenter", "synth", "train_prompt", "train_segmenter"]


def load_segmenter(
    name: str | None = None,
    checkpoint: str | os.PathLike | None = None,
    *,
    freeze: bool = True,
    **kwargs: Any,
):
    """A frozen RGB-D segmenter behind the package's one input convention.

    Args:
        name: a registered segmenter (``gp.list_models("dformer")``). ``None`` reads it from one
            of our checkpoints.
        checkpoint: an official ``.pth`` / ``.pth.tar`` file, one of our checkpoints (folder or
            ``model.safetensors``) or a ``train-segmenter`` run folder; ``None`` for random
            weights (then ``name`` is required).
        freeze: freeze the weights and keep BatchNorm in eval mode (the method's setting).
        **kwargs: builder options, e.g. ``num_classes=37`` (read from the file when omitted).

    Returns:
        A :class:`~geomprompt.models.segmenter.FrozenSegmenter` in eval mode:
        ``seg(rgb, depth=d)`` with ImageNet-normalised RGB ``(B,3,H,W)`` and depth ``(B,1,H,W)``
        on the 0..255 scale gives logits ``(B,K,H,W)``.
    """
    from geomprompt.models.io import CheckpointError, segmenter_name
    from geomprompt.models.official import load_segmenter_model
    from geomprompt.models.segmenter import FrozenSegmenter

    if name is not None and checkpoint is None and ("/" in name or Path(name).suffix):
        raise ValueError(
            f"load_segmenter({name!r}): the first argument is the segmenter's registered name; "
            f"pass a file as checkpoint={name!r} (with the name first for an official file)"
        )
    if checkpoint is not None and not Path(checkpoint).exists():
        raise CheckpointError(
            f"checkpoint {checkpoint} does not exist: expected an official .pth / .pth.tar "
            "file, one of our checkpoint folders or a train-segmenter run folder"
        )
    model = load_segmenter_model(segmenter_name(name, checkpoint), checkpoint, **kwargs)
    return FrozenSegmenter(model, freeze=freeze).eval()


def synth(out: str | os.PathLike, **options: Any) -> Path:
    """Procedural indoor RGB-D scenes in the SUN RGB-D layout (``geomprompt synth``).

    Args:
        out: the folder to write (RGB/, Depth/, labels/, train.txt, test.txt).
        **options: ``train``, ``test`` (image counts), ``size`` (``"96x128"``), ``seed``,
            ``jobs``, ``force``.

    Returns:
        The dataset folder.
    """
    from geomprompt.config import config_from_mapping
    from geomprompt.data.cli import SynthConfig
    from geomprompt.data.cli import synth as run

    return run(config_from_mapping({"out": str(out), **options}, SynthConfig))


def train_segmenter(
    data: str | os.PathLike,
    segmenter: str,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    force: bool = False,
    **options: Any,
) -> dict[str, Any]:
    """Train a DFormer / DFormerv2 / GeminiFusion on RGB-D data (``geomprompt train-segmenter``).

    Args:
        data: a dataset folder in the SUN RGB-D / NYUv2 layout.
        segmenter: a registered segmenter, e.g. ``"dformer_tiny"``.
        out: the run folder to write (``best/`` and ``last/`` checkpoints, ``config.yaml``).
        resume: continue the run in ``out`` exactly where it stopped.
        force: replace a run already in ``out``.
        **options: the command's other flags as keywords (``epochs=40``, ``crop="96x128"``, ...).

    Returns:
        The run summary (``best_miou``, ``steps``, the checkpoint folders, ...).
    """
    from geomprompt.config import config_from_mapping
    from geomprompt.training.cli import train_segmenter as run
    from geomprompt.training.config import SegmenterTrainConfig

    values = {"data": str(data), "segmenter": segmenter, "out": str(out), **options}
    return run(config_from_mapping(values, SegmenterTrainConfig), resume=resume, force=force)


def train_prompt(
    data: str | os.PathLike,
    segmenter_checkpoint: str | os.PathLike,
    out: str | os.PathLike,
    *,
    method: str = "geomprompt",
    segmenter: str | None = None,
    resume: bool = False,
    force: bool = False,
    **options: Any,
) -> dict[str, Any]:
    """Train GeomPrompt or GeomPrompt-Recovery against a frozen segmenter (``geomprompt train``).

    Args:
        data: a dataset folder in the SUN RGB-D / NYUv2 layout.
        segmenter_checkpoint: the frozen segmenter's weights (an official file, one of ours or a
            run folder).
        out: the run folder to write.
        method: ``"geomprompt"`` (RGB only) or ``"recovery"`` (repairs degraded depth).
        segmenter: the registered segmenter; ``None`` reads it from one of our checkpoints.
        resume: continue the run in ``out`` exactly where it stopped.
        force: replace a run already in ``out``.
        **options: the command's other flags as keywords (``encoder="vit_tiny_patch16_224"``,
            ``epochs=300``, ...).

    Returns:
        The run summary.
    """
    from geomprompt.config import config_from_mapping
    from geomprompt.models.io import segmenter_name
    from geomprompt.training.cli import train_prompt as run
    from geomprompt.training.config import PromptTrainConfig

    values = {
        "data": str(data),
        "segmenter": segmenter_name(segmenter, segmenter_checkpoint),
        "segmenter_checkpoint": str(segmenter_checkpoint),
        "out": str(out),
        "method": method,
        **options,
    }
    return run(config_from_mapping(values, PromptTrainConfig), resume=resume, force=force)

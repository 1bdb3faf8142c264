"""Checks of a command's input before any long work: one clear line naming the flag or file.

Two kinds, both raising ``ValueError`` / ``FileNotFoundError`` / ``FileExistsError``, which the
console script prints as ``geomprompt CMD: error: ...`` (exit 2):

* range checks of config fields (:func:`at_least`, :func:`in_range`, ...), called from the
  ``check()`` methods of the config dataclasses (see :func:`geomprompt.config.check_config`);
  the message names the flag, the value given and what is expected;
* checks of paths, called by the commands before they load models or data: an output that
  must be a file or a folder (:func:`output_file`, :func:`output_folder`), the checkpoint a
  run folder stands for and whether it is the kind of checkpoint its flag takes
  (:func:`checkpoints_in_use`), a training crop larger than every image (:func:`crop_note`).

Warnings go to stderr as one line, ``geomprompt CMD: warning: ...``; :func:`warn_once` says a
note at most once per command run (:func:`begin_command`, called by the console script, starts
a run). The depth-scale note (16-bit depth in millimetres) is said that way by the one place
that decodes depth, :func:`geomprompt.data.dataset.decode_depth`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from geomprompt.config import flag, own_output, writable
from geomprompt.constants import METHOD_LABELS

__all__ = [
    "at_least",
    "begin_command",
    "checkpoint_in_use",
    "checkpoint_kind",
    "checkpoints_in_use",
    "crop_note",
    "flag",
    "hw",
    "in_range",
    "output_file",
    "output_folder",
    "own_output",
    "positive",
    "scales_fit",
    "warn",
    "warn_once",
    "writable",
]


def _help(cfg: Any, name: str) -> str:
    for f in dataclasses.fields(cfg):
        if f.name == name:
            return str(f.metadata.get("help", ""))
    return ""


def _fail(cfg: Any, name: str, expected: str) -> ValueError:
    what = _help(cfg, name)
    value = getattr(cfg, name)
    shown = ",".join(str(v) for v in value) if isinstance(value, (list, tuple)) else value
    return ValueError(f"{flag(name)} {shown}: expected {expected}" + (f" ({what})" if what else ""))


def _values(value: Any) -> list[Any]:
    if value is None:
        return []
    return list(value) if isinstance(value, (list, tuple)) else [value]


def _check_finite(cfg: Any, name: str) -> None:
    """The field ``name`` holds no ``inf`` / ``nan`` (YAML ``.inf`` included)."""
    if not all(not isinstance(v, float) or math.isfinite(v) for v in _values(getattr(cfg, name))):
        raise _fail(cfg, name, "a finite number")


def at_least(cfg: Any, low: float, *names: str) -> None:
    """Each field ``names`` of ``cfg`` (a number or a list of them) is ``>= low`` (``None``
    passes: it means "default")."""
    for name in names:
        _check_finite(cfg, name)
        if not all(v >= low for v in _values(getattr(cfg, name))):
            raise _fail(cfg, name, f"a value >= {low:g}")


def positive(cfg: Any, *names: str) -> None:
    """Each field ``names`` of ``cfg`` (a number or a list of them) is ``> 0`` (``None``
    passes)."""
    for name in names:
        _check_finite(cfg, name)
        if not all(v > 0 for v in _values(getattr(cfg, name))):
            raise _fail(cfg, name, "a positive value (> 0)")


def in_range(cfg: Any, low: float, high: float, *names: str, open_low: bool = False) -> None:
    """Each field ``names`` of ``cfg`` (a number or a list of numbers) lies in ``[low, high]``
    (``(low, high]`` with ``open_low``); ``None`` passes."""
    for name in names:
        value = getattr(cfg, name)
        values = _values(value)
        _check_finite(cfg, name)
        lower_ok = (lambda v: v > low) if open_low else (lambda v: v >= low)
        if not all(lower_ok(v) and v <= high for v in values):
            bracket = "(" if open_low else "["
            kind = "values" if isinstance(value, (list, tuple)) else "a value"
            raise _fail(cfg, name, f"{kind} in {bracket}{low:g}, {high:g}]")


def hw(cfg: Any, name: str) -> tuple[int, int]:
    """The field ``name`` of ``cfg`` (text like ``480x640``) as ``(H, W)``, or an error naming
    the flag."""
    from geomprompt.utils import parse_hw

    try:
        return parse_hw(str(getattr(cfg, name)))
    except ValueError as err:
        raise ValueError(f"{flag(name)}: {err}") from None


def warn(command: str, message: str) -> None:
    """One warning line on stderr (first process only under torchrun)."""
    if os.environ.get("RANK", "0") == "0":
        print(f"geomprompt {command}: warning: {message}", file=sys.stderr, flush=True)


#: The command being run (set by :func:`begin_command`) and the notes already said in it.
_RUN: dict[str, Any] = {"command": None, "said": set()}


def begin_command(command: str | None) -> None:
    """Start a command run: :func:`warn_once` says each of its notes once from here on
    (``None``: library use, notes become Python warnings)."""
    _RUN["command"] = command
    _RUN["said"] = set()


def warn_once(key: str, message: str) -> None:
    """Say ``message`` unless a note under ``key`` was said already in this command run (this
    process): a warning line naming the command under the console script, else a Python
    ``UserWarning`` (library use)."""
    if key in _RUN["said"]:
        return
    _RUN["said"].add(key)
    if _RUN["command"] is None:
        import warnings

        warnings.warn(message, UserWarning, stacklevel=3)
    else:
        warn(_RUN["command"], message)


# ---------------------------------------------------------------------------------- paths
def output_file(flag_name: str, path: str | os.PathLike | None, example: str) -> None:
    """``path`` may be written as a file: not an existing folder, and its parent not a file."""
    if path is None:
        return
    p = Path(path)
    if p.is_dir():
        raise ValueError(
            f"{flag_name} {p} is a folder; expected the file to write, e.g. {flag_name} "
            f"{p / example}"
        )
    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(
                    f"{flag_name} {p}: {parent} is a file, so nothing can be written under it; "
                    "choose another path"
                )
            break


def output_folder(flag_name: str, path: str | os.PathLike | None) -> None:
    """``path`` may be used as a folder: not an existing file (nor under one)."""
    if path is None:
        return
    p = Path(path)
    for candidate in (p, *p.parents):
        if candidate.exists():
            if not candidate.is_dir():
                what = "is a file" if candidate == p else f"is under the file {candidate}"
                raise ValueError(
                    f"{flag_name} {p} {what}; expected a folder (new, or one this command "
                    "wrote before): choose another path"
                )
            break


def checkpoint_in_use(
    flag_name: str, path: str | os.PathLike | None, command: str = ""
) -> Path | None:
    """The checkpoint folder a folder given to ``flag_name`` stands for, said aloud when it is
    not the obvious one.

    A training run folder stands for its ``best/`` checkpoint, else ``last/`` (a run stopped
    before its first validation): the second case prints a warning naming ``last/``. A folder
    holding no checkpoint is an error that says so (and, for a run folder, why). Files and
    missing paths are left to the loader (``None``).
    """
    if path is None:
        return None
    p = Path(path)
    if not p.is_dir():
        return None
    from geomprompt.models.io import (
        CONFIG_NAME,
        RUN_CHECKPOINTS,
        WEIGHTS_NAME,
        resolve_checkpoint_dir,
    )

    if not (p / CONFIG_NAME).is_file() and not any(
        (p / sub / CONFIG_NAME).is_file() for sub in RUN_CHECKPOINTS
    ):
        if (p / "config.yaml").is_file():
            raise FileNotFoundError(
                f"{flag_name} {p} is a training run folder without a checkpoint: it has "
                "config.yaml but no best/ or last/ (the run stopped before writing its first "
                "checkpoint); run the training again, or pass a finished run"
            )
        raise FileNotFoundError(
            f"{flag_name} {p} is a folder without a checkpoint: expected {CONFIG_NAME} + "
            f"{WEIGHTS_NAME} in it, or a run folder with best/ or last/"
        )
    folder = resolve_checkpoint_dir(p)
    said = {
        "last": "the run has no best/ checkpoint (it stopped before its first validation), so "
        "its last/",
        ".best.old": "the run was stopped while replacing best/, so its previous best",
        ".last.old": "the run has no best/ and was stopped while replacing last/, so its "
        "previous last",
    }
    if folder.parent == p and folder.name in said:
        warn(
            command or "checkpoint",
            f"{flag_name} {p}: {said[folder.name]} checkpoint {folder} is used",
        )
    return folder


#: The config fields that name a checkpoint, in the order they are checked, and the kind of
#: checkpoint each takes (a segmenter's weights or a prompt method's module).
CHECKPOINT_FIELDS = ("segmenter_checkpoint", "prompt_checkpoint", "recovery_checkpoint")
_FIELD_KINDS = {
    "segmenter_checkpoint": "segmenter",
    "prompt_checkpoint": "geomprompt",
    "recovery_checkpoint": "recovery",
}
_KIND_LABELS = {"segmenter": "segmenter", **METHOD_LABELS}
_KIND_SOURCES = {
    "segmenter": "the frozen segmenter's weights (an official file or a `geomprompt "
    "train-segmenter` run)",
    "geomprompt": "a GeomPrompt module (a `geomprompt train --method geomprompt` run)",
    "recovery": "a GeomPrompt-Recovery module (a `geomprompt train --method recovery` run)",
}


def checkpoints_in_use(cfg: Any, command: str) -> None:
    """:func:`checkpoint_in_use` for each checkpoint field ``cfg`` has, then
    :func:`checkpoint_kind` for each."""
    for name in CHECKPOINT_FIELDS:
        if hasattr(cfg, name):
            checkpoint_in_use(flag(name), getattr(cfg, name), command)
    for name in CHECKPOINT_FIELDS:
        if hasattr(cfg, name):
            checkpoint_kind(cfg, name, command)
    from geomprompt.models.fingerprint import check_segmenter_weights

    check_segmenter_weights(cfg)


def segmenter_of(cfg: Any) -> None:
    """Set ``cfg.segmenter`` when it is not given: the model ``cfg.segmenter_checkpoint``
    records, else the segmenter its prompt checkpoints were trained for
    (:func:`geomprompt.models.io.segmenter_name`); a given name that contradicts the
    checkpoint is refused. A missing checkpoint is left to the loader."""
    from geomprompt.models.io import segmenter_name

    checkpoint = getattr(cfg, "segmenter_checkpoint", None)
    if checkpoint is not None and not Path(checkpoint).exists():
        raise FileNotFoundError(
            f"--segmenter-checkpoint {checkpoint} does not exist (an official DFormer/"
            "GeminiFusion file, one of our checkpoints, or a run folder)"
        )
    prompts = [getattr(cfg, n, None) for n in ("prompt_checkpoint", "recovery_checkpoint")]
    cfg.segmenter = segmenter_name(cfg.segmenter, checkpoint, *prompts)


def checkpoint_kind(cfg: Any, name: str, command: str) -> None:
    """A checkpoint of ours given to the field ``name`` of ``cfg`` is the kind that field takes
    (a segmenter's weights, a GeomPrompt or a GeomPrompt-Recovery module); else a
    ``ValueError`` that advises only a flag ``cfg`` (the command ``command``) has. Official
    files and paths that cannot be read are left to the loaders."""
    from geomprompt.models.io import CheckpointError, checkpoint_method, read_config

    path = getattr(cfg, name)
    if path is None:
        return
    try:
        config = read_config(path)
    except CheckpointError:
        return
    found = checkpoint_method(config) or "segmenter"
    wanted = _FIELD_KINDS[name]
    if found == wanted:
        return
    what = (
        f"a {config['model']} segmenter checkpoint"
        if found == "segmenter"
        else f"a {_KIND_LABELS[found]} checkpoint"
    )
    right = [n for n in CHECKPOINT_FIELDS if hasattr(cfg, n) and _FIELD_KINDS[n] == found]
    if right:
        advice = f"pass it as {flag(right[0])}"
        if found != "segmenter" and hasattr(cfg, "depth_source"):
            advice += f" with --depth-source {found}"
    else:
        advice = f"`geomprompt {command}` takes no {_KIND_LABELS[found]} checkpoint"
    raise ValueError(
        f"{flag(name)} {path} holds {what}, but {flag(name)} takes {_KIND_SOURCES[wanted]}: "
        f"{advice}"
    )


#: The sides (pixels) a scale of ``--scales`` may make of an image: at least a few pixels,
#: at most what fits in memory.
SCALED_SIDES = (8, 8192)


def scales_fit(scales: Sequence[float], image: str | os.PathLike) -> None:
    """The smallest and largest of ``--scales`` keep ``image`` (read from its header) between
    :data:`SCALED_SIDES` pixels a side; else a ``ValueError`` with the sizes they make."""
    from PIL import Image

    with Image.open(image) as img:
        w, h = img.size
    low, high = SCALED_SIDES
    for scale in (min(scales), max(scales)):
        sh, sw = round(h * scale), round(w * scale)
        if min(sh, sw) < low:
            raise ValueError(
                f"--scales {scale:g} makes the {h}x{w} images {sh}x{sw}: expected scales of at "
                f"least {low / min(h, w):.2g} (each side {low} pixels or more)"
            )
        if max(sh, sw) > high:
            raise ValueError(
                f"--scales {scale:g} makes the {h}x{w} images {sh}x{sw}, more than fits in "
                f"memory: expected scales of at most {high / max(h, w):.3g} (each side {high} "
                "pixels or less)"
            )


def crop_note(
    crop: tuple[int, int], scales: Sequence[float], images: Iterable[str | os.PathLike]
) -> str | None:
    """A note when the training ``crop`` (HxW) is larger than every image, even scaled by the
    largest of ``scales`` (every crop would be mostly padding); ``None`` as soon as one image
    is large enough. Sizes are read from the file headers."""
    from PIL import Image

    top = max(scales) if scales else 1.0
    largest: tuple[int, int] | None = None
    for path in images:
        try:
            with Image.open(path) as img:
                w, h = img.size
        except Exception:  # unreadable files are reported by the dataset itself
            continue
        sh, sw = max(1, round(h * top)), max(1, round(w * top))
        if sh >= crop[0] and sw >= crop[1]:
            return None
        if largest is None or h * w > largest[0] * largest[1]:
            largest = (h, w)
    if largest is None:
        return None
    h, w = largest
    sh, sw = max(1, round(h * top)), max(1, round(w * top))
    fit = (h, w) if top >= 1 else (sh, sw)  # a crop every scaled image fills
    return (
        f"--crop {crop[0]}x{crop[1]} (HxW) is larger than every training image even at the "
        f"largest --scales {top:g} (largest image {h}x{w}, {sh}x{sw} scaled): every crop is "
        f"mostly padding; pass --crop {min(crop[0], fit[0])}x{min(crop[1], fit[1])} or smaller"
        + ("" if top >= 1 else " (or --scales up to 1)")
    )

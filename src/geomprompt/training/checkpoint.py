"""Run folders and atomic training checkpoints.

A run folder holds ``config.yaml`` (the resolved config), ``last/`` and ``best/`` and, when
``tensorboard`` is installed, ``tb/`` (:class:`~geomprompt.training.logs.ScalarLog`). ``last/``
and ``best/`` are our checkpoint format (``model.safetensors`` + ``config.json``, loadable by
:func:`geomprompt.models.io.from_pretrained`); ``last/`` also has ``ema.safetensors`` and
``trainer_state.pt`` (optimizer, scaler, step, epoch, best metric).

A checkpoint folder is written beside its target as ``.NAME.tmp`` and swapped in with two
renames (``NAME -> .NAME.old``, ``.NAME.tmp -> NAME``), so a crash at any point leaves either the
old or the new checkpoint complete: ``NAME`` whenever it exists, else ``.NAME.old`` (used by
:func:`load_last`, and renamed back to ``NAME`` by ``--resume``). Both hold the same keys as
the model :meth:`~geomprompt.training.tasks.Task.saveable` returns.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from geomprompt.models.io import StateDictDiff, save_pretrained

TRAINER_STATE = "trainer_state.pt"
EMA_WEIGHTS = "ema.safetensors"


def prepare_run_dir(out: str | Path, resume: bool, force: bool) -> Path:
    """Create ``out`` or check it may be reused: an existing run needs ``--resume`` or
    ``--force`` (which deletes its checkpoints and logs)."""
    run = Path(out)
    existing = run.exists() and any(run.iterdir())
    if existing and not (resume or force):
        raise FileExistsError(
            f"{run} already holds a run; pass --resume to continue it or --force to start over "
            "(deleting its checkpoints)"
        )
    if resume and last_checkpoint(run) is None:
        raise FileNotFoundError(
            f"--resume: {run} has no last/{TRAINER_STATE} to continue from (drop --resume to "
            "start a new run)"
        )
    if resume:
        for name in ("last", "best"):
            recover(run, name)
    if force and not resume and run.exists():
        for child in ("last", "best", "tb", ".last.old", ".best.old", "summary.json"):
            target = run / child
            if target.is_dir():
                shutil.rmtree(target)
            elif target.exists():
                target.unlink()
    run.mkdir(parents=True, exist_ok=True)
    return run


def _swap_in(tmp: Path, final: Path) -> None:
    old = final.parent / f".{final.name}.old"
    if final.exists():
        if old.exists():
            shutil.rmtree(old)  # a leftover: ``final`` is complete
        final.rename(old)
    # Without ``final`` (a crash between the two renames of the last swap), ``old`` is the only
    # complete checkpoint: it goes only once ``tmp`` has taken its place.
    tmp.rename(final)
    if old.exists():
        shutil.rmtree(old)


def recover(run: Path, name: str) -> None:
    """Put ``run/.NAME.old`` back as ``run/NAME`` when a crash between the two renames of a swap
    left only the former."""
    final, old = run / name, run / f".{name}.old"
    if not final.exists() and old.is_dir():
        old.rename(final)


def save_checkpoint(
    run: Path,
    name: str,
    model: nn.Module,
    *,
    ema: nn.Module | None = None,
    trainer_state: dict[str, Any] | None = None,
    metadata: dict[str, Any] | None = None,
) -> Path:
    """Write ``run/name/`` atomically. ``model`` is what ``from_pretrained`` rebuilds."""
    final = run / name
    tmp = run / f".{name}.tmp"
    if tmp.exists():
        shutil.rmtree(tmp)
    save_pretrained(model, tmp, **(metadata or {}))
    if ema is not None:
        state = {k: v.detach().cpu().contiguous() for k, v in ema.state_dict().items()}
        save_file(state, str(tmp / EMA_WEIGHTS))
    if trainer_state is not None:
        torch.save(trainer_state, tmp / TRAINER_STATE)
    _swap_in(tmp, final)
    return final


def load_state(module: nn.Module, state: dict[str, torch.Tensor], source: Path) -> None:
    """Load ``state`` (read from ``source``) into ``module`` exactly, or say what differs."""
    diff = StateDictDiff.of(module, state)
    if diff:  # a ValueError: the CLI prints it as one line
        raise ValueError(
            f"{source} does not fit the model this config builds (missing {diff.missing[:5]}, "
            f"unexpected {diff.unexpected[:5]}, other shapes {diff.shapes[:5]}): resume with the "
            "settings the run was started with"
        )
    module.load_state_dict(state)


def last_checkpoint(run: str | Path) -> Path | None:
    """The folder of ``run``'s last checkpoint: ``last/``, or ``.last.old`` when a crash fell
    between the two renames of a swap; ``None`` when the run has none."""
    for name in ("last", ".last.old"):
        if (Path(run) / name / TRAINER_STATE).is_file():
            return Path(run) / name
    return None


def load_last(run: Path) -> tuple[Path, dict[str, torch.Tensor], dict | None, dict]:
    """``(folder, model_state, ema_state or None, trainer_state)`` of ``run``'s last checkpoint."""
    folder = last_checkpoint(run) or run / "last"
    model_state = load_file(str(folder / "model.safetensors"))
    ema_state = load_file(str(folder / EMA_WEIGHTS)) if (folder / EMA_WEIGHTS).is_file() else None
    trainer_state = torch.load(folder / TRAINER_STATE, map_location="cpu", weights_only=True)
    return folder, model_state, ema_state, trainer_state

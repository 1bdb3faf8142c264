"""What a command may write: never over or into its inputs, never into a training run, and
nothing that exists replaced without ``--force`` (docs/outputs.md).

Checked before any work, by :func:`check_outputs` (the console script calls it for every
command through :func:`geomprompt.config.own_output`) and :func:`claim` (a command's
own list of the files it is about to write, e.g. ``predict``'s per-input outputs):

1. An output is not one of the command's inputs (:func:`input_paths`) and lies inside none;
   what a command replaces as a whole (a file, a recording's output folder) holds none either.
   Paths are compared after resolving symbolic links. ``--force`` does not lift this.
2. Only ``train`` / ``train-segmenter`` write into a training run folder (a folder with
   ``config.yaml`` and ``best/`` or ``last/``); ``--force`` does not lift this either.
3. A file a command writes that exists already is replaced only with ``--force``; the error
   names the file. The files of each command are :data:`WRITES`; commands that continue their
   own earlier work say so (``sweep --resume``, ``train --resume``, ``demo`` and
   ``reproduce`` continuing their folder) and check the rest themselves.

Result files go to a temporary name beside them first and are renamed when complete
(:func:`geomprompt.utils.atomic_write`), so a refused or failed run leaves nothing under the
final name that would block its rerun.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from geomprompt.names import dump_header, flag

__all__ = [
    "WRITES",
    "check_apart",
    "check_outputs",
    "claim",
    "continued",
    "in_folder",
    "input_paths",
    "removed_on_failure",
    "run_folder_above",
]

#: Config fields that name what a command reads (besides every ``*_checkpoint`` field).
INPUT_FIELDS = (
    "inputs", "file", "data", "val_data", "calibration_data", "depth", "router", "results",
    "prompt_graph", "sequences", "judge", "demo",
)  # fmt: skip
#: Config fields that name what a command writes.
OUTPUT_FIELDS = ("out", "rerun")
#: Commands that continue their own earlier run in ``--out``, and the file (with the text it
#: starts with) that shows an earlier run of it wrote there.
CONTINUES = {
    "demo": ("config.yaml", dump_header("demo")),
    "reproduce": ("plan.sh", "#!/usr/bin/env bash\n# The GeomPrompt paper's experiments"),
}
#: Commands that write training runs (rule 2 does not apply to their ``--out``).
_TRAINING = ("train", "train-segmenter")


def _folder(*names: str) -> Callable[[Path], list[Path]]:
    # an --out that is a file is the command's own error (a folder expected)
    return lambda out: [] if out.is_file() else [out / n for n in names]


def _beside(*suffixes: str) -> Callable[[Path], list[Path]]:
    # an --out that is a folder is the command's own error (a file expected)
    return lambda out: [] if out.is_dir() else [out, *(out.with_suffix(s) for s in suffixes)]


#: The files each command writes, from its ``--out`` (rule 3); commands not listed check
#: their own (``synth``, ``train``, ``export``, ``predict``) or continue their own folder.
WRITES: dict[str, Callable[[Path], list[Path]]] = {
    "eval": _beside(".config.yaml", ".examples.npz"),
    "bench": _beside(".md", ".config.yaml"),
    "report": _folder(
        "tables.md",
        "tables.tex",
        "robustness.png",
        "ablations.png",
        "qualitative.png",
        "config.yaml",
    ),  # fmt: skip
    "fit-router": _folder("router.json", "fit.json", "config.yaml"),
    "stream-eval": _folder("stream.json", "stream.md", "stream.png", "config.yaml"),
    "alternatives": _folder("alternatives.json", "alternatives.md", "config.yaml"),
    "sweep": _folder("sweep.json", "sweep.csv", "robustness.png", "cells", "config.yaml"),
}


def _real(path: str | os.PathLike) -> Path:
    return Path(os.path.realpath(os.fspath(path)))


def _values(value: Any) -> list[str]:
    if value is None or isinstance(value, bool):
        return []
    return [str(v) for v in value] if isinstance(value, (list, tuple)) else [str(value)]


def input_paths(cfg: Any) -> list[tuple[str, Path]]:
    """``(flag, path)`` of every existing file or folder ``cfg`` reads (:data:`INPUT_FIELDS`
    and the ``*_checkpoint`` fields); a name that is no path (a model name) is left out."""

    found = []
    for f in dataclasses.fields(cfg):
        if f.name in INPUT_FIELDS or f.name.endswith("_checkpoint"):
            for value in _values(getattr(cfg, f.name)):
                if value and os.path.exists(value):
                    named = f.metadata.get("positional") and f.metadata.get("metavar")
                    found.append((named or flag(f.name), Path(value)))
    return found


def _overlap(out: Path, inp: Path, whole: bool) -> str | None:
    """How the output ``out`` meets the input ``inp`` (both resolved): ``"is"``, ``"lies
    inside"`` or, when ``out`` is replaced as a whole, ``"holds"``; ``None``: apart."""
    if out == inp:
        return "is"
    if inp in out.parents:
        return "lies inside"
    if whole and out in inp.parents:
        return "holds"
    return None


def check_apart(
    outputs: Iterable[tuple[str, str | os.PathLike]],
    inputs: Iterable[tuple[str, str | os.PathLike]],
    whole: bool = False,
) -> None:
    """Rule 1: no output of ``outputs`` (``(what, path)``) is, lies inside or (``whole``: it is
    replaced as a whole) holds an input of ``inputs``; else a ``ValueError`` naming both."""
    ins = [(what, Path(p), _real(p)) for what, p in inputs]
    for what, out in outputs:
        real = _real(out)
        for in_what, shown, in_real in ins:
            how = _overlap(real, in_real, whole)
            if how is not None:
                raise ValueError(
                    f"{what} {out} {how} the input {in_what} {shown}: an output never replaces "
                    "or goes into what a command reads (--force or not); choose another output"
                )


def run_folder_above(path: str | os.PathLike) -> Path | None:
    """The training run folder (``config.yaml`` with ``best/`` or ``last/``) that ``path`` is
    or lies inside, else ``None``."""
    real = _real(path)
    for folder in (real, *real.parents):
        if (folder / "config.yaml").is_file() and any(
            (folder / m).is_dir() for m in ("best", "last", ".last.old")
        ):
            return folder
    return None


def check_outputs(cfg: Any, command: str) -> None:
    """Rules 1-3 for ``cfg``'s outputs (:data:`OUTPUT_FIELDS`) as the command ``command`` is
    about to write them; a ``ValueError`` or ``FileExistsError`` naming the output."""

    outs = [
        (flag(name), value)
        for name in OUTPUT_FIELDS
        if hasattr(cfg, name)
        for value in _values(getattr(cfg, name))
    ]
    if not outs:
        return
    check_apart(outs, input_paths(cfg), whole=False)
    if command not in _TRAINING:
        for what, out in outs:
            run = run_folder_above(out)
            if run is not None:
                raise ValueError(
                    f"{what} {out} is inside the training run {run}, which only `geomprompt "
                    "train` writes (--force or not): choose an output outside it"
                )
    if command == "demo":  # reproduce checks it when it runs (not for --print)
        continued(Path(cfg.out), command, bool(getattr(cfg, "force", False)))
    files = WRITES.get(command)
    if files is not None and not getattr(cfg, "resume", False):
        claim(files(Path(cfg.out)), bool(getattr(cfg, "force", False)))


def continued(out: Path, command: str, force: bool) -> None:
    """A command of :data:`CONTINUES` writes into an existing, non-empty ``out`` only when an
    earlier run of it wrote there (its marker file says so) or with ``force``; else a
    ``FileExistsError`` naming what is there."""
    if force or not out.is_dir():
        return
    entries = sorted(p.name for p in out.iterdir())
    name, start = CONTINUES[command]
    own = out / name
    if not entries or (own.is_file() and own.read_text(errors="replace").startswith(start)):
        return
    more = f" and {len(entries) - 1} more" if len(entries) > 1 else ""
    raise FileExistsError(
        f"--out {out} holds files no earlier `geomprompt {command}` wrote ({entries[0]}{more}): "
        "pass --force to write into it anyway, or choose a new folder (nothing was changed)"
    )


def claim(paths: Iterable[Path], force: bool, flag_name: str = "--out") -> None:
    """Rule 3: none of ``paths`` (the files and folders a command is about to write) exists,
    unless ``force``; else a ``FileExistsError`` naming the first that does."""
    if force:
        return
    for path in paths:
        if os.path.lexists(path):
            raise FileExistsError(
                f"{path} exists and would be replaced: pass --force to replace it, or choose "
                f"another {flag_name} (nothing was changed)"
            )


def in_folder(flag_name: str, path: Path) -> None:
    """The file ``path`` can be created now: its folder exists and is writable, and it is not
    itself a folder; else a ``ValueError`` naming ``flag_name``."""
    folder = path.parent
    if path.is_dir():
        raise ValueError(f"{flag_name} {path} is a folder; expected a file name to write")
    if not folder.is_dir():
        raise ValueError(
            f"{flag_name} {path}: the folder {folder} does not exist; create it, or choose a "
            "file in an existing folder"
        )
    writable(flag_name, path)


@contextlib.contextmanager
def removed_on_failure(
    paths: Iterable[Path], keep: tuple[type[BaseException], ...] = ()
) -> Iterator[None]:
    """Of ``paths``, those that do not exist yet are removed again when the block raises
    (but one of ``keep``), so a failed run leaves nothing that blocks its rerun."""
    import shutil

    fresh = [p for p in paths if not os.path.lexists(p)]
    try:
        yield
    except keep:
        raise
    except BaseException:
        for p in fresh:
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            elif os.path.lexists(p):
                p.unlink()
        raise


#: Room left in a file name for what is written beside an output (``.config.yaml``, ...).
_NAME_ROOM = 20


def writable(flag_name: str, path: str | os.PathLike) -> None:
    """``path`` (a file or folder to write, existing or not) can be created: each name in it
    fits the file system and the nearest existing folder above it (or ``path``) is writable;
    else a ``ValueError`` naming ``flag_name``."""
    p = Path(path)
    existing = next((c for c in (p, *p.parents) if _exists(c)), Path("."))
    folder = existing if existing.is_dir() else existing.parent
    try:
        name_max = os.pathconf(folder, "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    for part in p.parts:
        room = _NAME_ROOM if part == p.name else 0
        if len(part.encode()) + room > name_max:
            raise ValueError(
                f"{flag_name}: the name {part[:40]}... is {len(part.encode())} bytes, longer "
                f"than the {name_max - room} this file system allows here: choose a shorter name"
            )
    if existing.is_file():
        ok = os.access(existing, os.W_OK)
    else:
        ok = _can_create_in(existing)
    if not ok:
        raise ValueError(
            f"{flag_name} {p}: {existing} is not writable (read-only folder or file system, or "
            "no permission): choose a folder you can write to"
        )


def _exists(path: Path) -> bool:
    """``path.exists()``, ``False`` for a name the file system refuses (too long)."""
    try:
        return path.exists()
    except OSError:
        return False


def _can_create_in(folder: Path) -> bool:
    """Whether a file can be created in ``folder`` (tried, as permissions alone do not say
    it for read-only file systems or root)."""
    import tempfile

    try:
        fd, name = tempfile.mkstemp(prefix=".geomprompt-write-test-", dir=folder)
    except OSError:
        return False
    os.close(fd)
    os.unlink(name)
    return True

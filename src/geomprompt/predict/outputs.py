"""What ``geomprompt predict`` writes, checked before any model loads by the rules of
:mod:`geomprompt.outputs` (never over or inside an input, nothing replaced without
``--force``), and what ``--resume`` may continue."""

from __future__ import annotations

from pathlib import Path

from geomprompt.outputs import check_apart, claim, in_folder

__all__ = ["claim_predict", "predict_outputs"]

_MCAP_END = b"\x89MCAP0\r\n"  # the magic an MCAP file ends with once it is finished


def predict_outputs(
    out: Path, jobs: list[tuple[str, Path, Path | None]], mcap_file: bool
) -> list[tuple[Path, bool]]:
    """``(path, whole)`` of what ``predict`` writes for ``jobs`` (its
    :func:`~geomprompt.predict.io.input_jobs`) under ``out``: ``whole`` for what it replaces
    as a whole (a recording's output, a folder's or a video's frame folder)."""
    from geomprompt.predict.io import unique_stem

    if mcap_file:
        return [(out, True)]
    found = [(out / "config.yaml", False), (out / "predictions.json", False)]
    used: set[str] = set()
    for kind, path, _ in jobs:
        if kind == "image":
            stem = unique_stem(path.stem, used)
            names = [f"{stem}_labels.png", f"{stem}_overlay.png", f"{stem}_prompt.png"]
            found += [(out / n, False) for n in (*names, f"{stem}.json")]
        else:
            name = path.stem if path.is_file() else path.name.replace(":", "")
            stem = unique_stem(name, used)
            found += [(out / stem, True)]
            found += [] if kind == "folder" else [(out / f"{stem}.json", False)]
    return found


def claim_predict(
    out: Path, jobs: list[tuple[str, Path, Path | None]], mcap_file: bool,
    rerun: Path | None, force: bool, resume: bool = False, realsense: Path | None = None,
) -> list[Path]:  # fmt: skip
    """The outputs of ``predict`` (:func:`predict_outputs`, ``--rerun`` and
    ``--realsense-bag``): none is, holds or lies inside an input; none exists unless ``force``
    (or, with ``resume``, the recording output of a killed run, :func:`check_resume`). Returns
    their paths."""
    files = (("--out", out if mcap_file else None), ("--rerun", rerun),
             ("--realsense-bag", realsense))  # fmt: skip
    for what, file in files:
        if file is not None:
            in_folder(what, file)
    targets = predict_outputs(out, jobs, mcap_file)
    targets += [(file, True) for what, file in files[1:] if file is not None]
    inputs = [("INPUT", path) for _, path, _ in jobs]
    inputs += [("--depth", depth) for _, _, depth in jobs if depth is not None]
    for path, whole in targets:
        shown = next((what for what, file in files if file == path), "output")
        check_apart([(shown, path)], inputs, whole=whole)
    continued = check_resume(targets, jobs, rerun, force, realsense) if resume else None
    claim([p for p, _ in targets if p != continued], force)
    return [p for p, _ in targets]


def check_resume(
    targets: list[tuple[Path, bool]], jobs: list[tuple[str, Path, Path | None]],
    rerun: Path | None, force: bool, realsense: Path | None = None,
) -> Path:  # fmt: skip
    """``--resume``: the recording output it continues (the run's one recording's), which a
    killed run left unfinished; else a ``ValueError`` that says why not."""
    if force:
        raise ValueError("--resume continues a killed run, --force starts it over: give one")
    if rerun is not None:
        raise ValueError(
            "--resume continues the recording output only (a Rerun file cannot be continued): "
            "drop --rerun, or start over with --force"
        )
    if realsense is not None:
        raise ValueError(
            "--resume continues the recording output only (a RealSense bag cannot be "
            "continued): drop --realsense-bag, or start over with --force"
        )
    kinds = [kind for kind, _, _ in jobs]
    if kinds != ["recording"]:
        raise ValueError("--resume continues the run of one recording: give that one INPUT")
    target = next(p for p, whole in targets if whole)
    file = target if target.suffix.lower() == ".mcap" else target / f"{target.name}.mcap"
    if not file.is_file():
        raise ValueError(f"--resume: {file} does not exist, so there is no run to continue")
    with open(file, "rb") as f:
        f.seek(max(0, file.stat().st_size - len(_MCAP_END)))
        if f.read() == _MCAP_END:
            raise ValueError(
                f"--resume: {file} is finished (its run was not killed): nothing to continue; "
                "pass --force to segment the recording again"
            )
    return target

"""Checks of ``geomprompt alternatives``' input before anything is loaded: one line naming the
flag, what was found and what to pass."""

from __future__ import annotations

from pathlib import Path

from geomprompt.evaluation.alternatives.config import AlternativesConfig

__all__ = ["check_segmenter_run", "start_alternatives"]

COMMAND = "alternatives"
#: The fields naming the checkpoints every run needs, and what each is.
_REQUIRED = {
    "segmenter_checkpoint": "the frozen RGB-D segmenter's weights",
    "prompt_checkpoint": "a `geomprompt train --method geomprompt` run",
    "recovery_checkpoint": "a `geomprompt train --method recovery` run",
}
#: The segmenter runs beside the frozen one: field -> what each must be.
_SEGMENTER_RUNS = {
    "dropout_checkpoint": "a `geomprompt train-segmenter --modality-dropout P` run (P > 0)",
    "rgb_only_checkpoint": "a `geomprompt train-segmenter --depth-input zeros` run",
}


def check_segmenter_run(cfg: AlternativesConfig, name: str) -> None:
    """The segmenter run given to ``name`` (``dropout_checkpoint`` / ``rgb_only_checkpoint``)
    exists, holds a segmenter and, where its metadata says how it was trained, was trained as
    that flag says; else one ``FileNotFoundError`` / ``ValueError`` line. Official files record
    nothing of their training and are taken as given."""
    from geomprompt import checks
    from geomprompt.config import flag
    from geomprompt.models.io import CheckpointError, checkpoint_method, read_config

    path = getattr(cfg, name)
    if path is None:
        return
    wanted = _SEGMENTER_RUNS[name]
    if not Path(path).exists():
        raise FileNotFoundError(f"{flag(name)} {path} does not exist; expected {wanted}")
    checks.checkpoint_in_use(flag(name), path, COMMAND)
    try:
        config = read_config(path)
    except CheckpointError:
        return  # an official file: the loader checks it
    method = checkpoint_method(config)
    if method is not None:
        raise ValueError(
            f"{flag(name)} {path} holds a {method} module, not a segmenter: expected {wanted}"
        )
    dropout = config.get("modality_dropout")
    depth_input = config.get("depth_input")
    if name == "dropout_checkpoint" and depth_input == "zeros":
        raise ValueError(
            f"{flag(name)} {path} is an RGB-only model (trained with --depth-input zeros): pass "
            f"it as --rgb-only-checkpoint; {flag(name)} takes {wanted}"
        )
    if name == "dropout_checkpoint" and dropout is not None and not float(dropout) > 0:
        raise ValueError(
            f"{flag(name)} {path} was trained without modality dropout (modality_dropout "
            f"{dropout}): expected {wanted}"
        )
    if name == "rgb_only_checkpoint" and depth_input is not None and depth_input != "zeros":
        raise ValueError(
            f"{flag(name)} {path} was trained on depth (depth_input {depth_input}), so it is no "
            f"RGB-only model: expected {wanted}"
        )


def start_alternatives(cfg: AlternativesConfig) -> None:
    """Check ``cfg`` (its settings, ``--out``, every checkpoint, ``--router``, ``--sequences``)
    before any model or image is loaded."""
    from geomprompt import checks
    from geomprompt.config import check_config, flag

    check_config(cfg)
    checks.output_folder("--out", cfg.out)
    if not Path(str(cfg.data)).is_dir():
        raise FileNotFoundError(
            f"--data {cfg.data} is not a folder; expected a dataset folder in the SUN RGB-D / "
            "NYUv2 layout (e.g. one written by `geomprompt synth`)"
        )
    for name, what in _REQUIRED.items():
        path = getattr(cfg, name)
        if not Path(str(path)).exists():
            raise FileNotFoundError(f"{flag(name)} {path} does not exist; expected {what}")
    checks.checkpoints_in_use(cfg, COMMAND)
    for name in _SEGMENTER_RUNS:
        check_segmenter_run(cfg, name)
    if cfg.router is not None:
        from geomprompt.routing.router import load_router

        load_router(cfg.router)
    if cfg.sequences is not None:
        from geomprompt.evaluation.routed.sequences import read_sequences, sequence_frames

        sequence_frames(read_sequences(cfg.sequences), cfg.split, str(cfg.sequences))

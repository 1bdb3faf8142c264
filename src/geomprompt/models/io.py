"""Our own checkpoint format: ``model.safetensors`` + ``config.json`` in one folder.

``config.json`` holds ``{"format": "geomprompt", "version": 1, "model": <registered name>,
"kwargs": {...}}`` plus free metadata (training run, metrics). A training run folder is accepted
wherever a checkpoint is asked for: its ``best/`` checkpoint is used (else ``last/``).

Prompt checkpoints (GeomPrompt, GeomPrompt-Recovery) are loaded and checked by one function,
:func:`load_prompt`, wherever a command takes ``--prompt-checkpoint`` or
``--recovery-checkpoint``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch import nn

from geomprompt.constants import METHOD_LABELS, PROMPT_FLAGS, PROMPT_METHODS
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


#: The checkpoints of a training run folder, in the order one stands for the run: ``best/``,
#: else ``last/``; a run killed between the two renames that swap a new checkpoint in
#: (:mod:`geomprompt.training.checkpoint`) holds the previous one as ``.best.old`` /
#: ``.last.old`` instead.
RUN_CHECKPOINTS = ("best", ".best.old", "last", ".last.old")


def resolve_checkpoint_dir(path: str | os.PathLike) -> Path:
    """A checkpoint folder, its ``model.safetensors``, or a run folder -> the checkpoint folder
    (for a run folder the first complete one of :data:`RUN_CHECKPOINTS`)."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if path.is_file():
        if path.suffix != ".safetensors":
            raise CheckpointError(
                f"{path} is not a geomprompt checkpoint (expected a folder with {CONFIG_NAME} and "
                f"{WEIGHTS_NAME}, or a training run folder)"
            )
        if not (path.parent / CONFIG_NAME).is_file():
            raise CheckpointError(
                f"{path} has no {CONFIG_NAME} beside it (in {path.parent.resolve()}): a "
                f"checkpoint is a folder holding both {CONFIG_NAME} and {WEIGHTS_NAME}; copy "
                "the whole folder and pass the folder"
            )
        path = path.parent
    for candidate in (path, *(path / name for name in RUN_CHECKPOINTS)):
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
    return _config_in(resolve_checkpoint_dir(path))


def _config_in(directory: Path) -> dict[str, Any]:
    """The ``config.json`` of the checkpoint folder ``directory`` (already resolved)."""
    try:
        config = json.loads((directory / CONFIG_NAME).read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{directory / CONFIG_NAME} is not valid JSON: {err}") from None
    if not isinstance(config, dict):
        raise CheckpointError(
            f"{directory / CONFIG_NAME} holds a JSON {type(config).__name__}, not the mapping a "
            "geomprompt checkpoint config is: pass the folder `geomprompt train` or "
            "`train-segmenter` wrote (or save_pretrained)"
        )
    if config.get("format") != FORMAT or "model" not in config:
        raise CheckpointError(f"{directory / CONFIG_NAME} is not a geomprompt checkpoint config")
    return config


def segmenter_name(
    name: str | None,
    checkpoint: str | os.PathLike | None,
    *prompts: str | os.PathLike | nn.Module | None,
) -> str:
    """The frozen segmenter's registered name (``--segmenter``): ``name``; else the model one
    of our segmenter checkpoints records; else the segmenter one of our ``prompts`` checkpoints
    was trained for (official files record none: then the name is required). A ``name`` that
    contradicts what ``checkpoint`` records is refused."""
    recorded = None
    if checkpoint is not None and is_geomprompt_checkpoint(checkpoint):
        config = read_config(checkpoint)
        recorded = str(config["model"]) if checkpoint_method(config) is None else None
    if name is not None:
        if recorded is not None and recorded != name:
            raise CheckpointError(
                f"--segmenter {name}, but {checkpoint} holds a {recorded} checkpoint: drop "
                "--segmenter (it is read from the checkpoint) or pass a checkpoint of "
                f"{name}"
            )
        return name
    if recorded is not None:
        return recorded
    for prompt in prompts:
        if isinstance(prompt, (str, os.PathLike)) and is_geomprompt_checkpoint(prompt):
            trained_for = read_config(prompt).get("segmenter")
            if trained_for:
                return str(trained_for)
    raise CheckpointError(
        f"name the segmenter (e.g. segmenter='dformer_base', --segmenter dformer_base) for "
        f"{checkpoint or 'random weights'}: only this package's own checkpoints record "
        "which model they hold"
    )


def depth_encoding(checkpoint: str | os.PathLike | None) -> str | None:
    """The depth encoding (:mod:`geomprompt.depth_encoding`) one of our segmenter
    checkpoints records under ``"depth_encoding"``; ``None`` when it records none or is an
    official file (whose encoding is the default, ``minmax8``)."""
    if checkpoint is None or not is_geomprompt_checkpoint(checkpoint):
        return None
    found = read_config(checkpoint).get("depth_encoding")
    return None if found is None else str(found)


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
    return _build(directory, _config_in(directory), expected_model, overrides)


def _build(
    directory: Path, config: dict[str, Any], expected_model: str | None, overrides: dict[str, Any]
) -> nn.Module:
    """The model of the checkpoint folder ``directory`` (resolved, ``config`` read), loaded."""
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
        file = directory / WEIGHTS_NAME
        raise CheckpointError(
            f"cannot read {file} ({err}): the file is damaged or truncated "
            f"({file.stat().st_size} bytes); copy or write the checkpoint again"
        ) from None
    return load_exactly(model, state, f"{directory}", f"{name}{kwargs}")


def load_exactly(model: nn.Module, state: dict[str, torch.Tensor], source: str, what: str) -> Any:
    """``model`` with ``state`` loaded strictly, or a :class:`CheckpointError` saying that
    ``source`` does not fit ``what`` and naming the keys that differ."""
    diff = StateDictDiff.of(model, state)
    if diff:
        raise CheckpointError(
            f"{source} does not fit {what}: missing {diff.missing[:8]}, unexpected "
            f"{diff.unexpected[:8]}, mis-shaped {diff.shapes[:8]}"
        )
    model.load_state_dict(state, strict=True)
    return model


@dataclass(frozen=True)
class StateDictDiff:
    """How a state dict differs from a module's own: the one comparison behind every strict load.

    Attributes:
        missing: the module's keys the state dict lacks, sorted.
        unexpected: the state dict's keys the module lacks, sorted.
        shapes: ``"key: file (..) vs model (..)"`` for the shared keys whose shapes differ, sorted.
    """

    missing: list[str]
    unexpected: list[str]
    shapes: list[str]

    @classmethod
    def of(cls, module: nn.Module, state: dict[str, torch.Tensor]) -> StateDictDiff:
        own = module.state_dict()
        shapes = [
            f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
            for k in sorted(set(own) & set(state))
            if own[k].shape != state[k].shape
        ]
        return cls(sorted(set(own) - set(state)), sorted(set(state) - set(own)), shapes)

    def __bool__(self) -> bool:
        return bool(self.missing or self.unexpected or self.shapes)


# ------------------------------------------------------------------- prompt checkpoints
_VARIANT_NAMES = {
    "constant_scale": "constant s=80",
    "no_adapter": "no PromptAdapter",
    "no_lowpass": "no low-pass",
    "no_regularisers": "no TV/magnitude reg.",
    "frozen_vit": "frozen ViT",
}


class PromptMethodError(CheckpointError):
    """A prompt checkpoint of the other method (GeomPrompt where Recovery was asked, or back).

    Attributes:
        found: the checkpoint's method, ``"geomprompt"`` or ``"recovery"``.
        wanted: the method asked for.
    """

    def __init__(self, message: str, found: str, wanted: str) -> None:
        super().__init__(message)
        self.found = found
        self.wanted = wanted


@dataclass
class PromptCheckpoint:
    """A loaded prompt module and what its checkpoint says about it.

    Attributes:
        module: the GeomPrompt / GeomPrompt-Recovery module, in eval mode.
        method: ``"geomprompt"`` or ``"recovery"``.
        segmenter: the frozen segmenter it was trained for (``None`` when not recorded).
        info: what evaluation stores: ``prompt_checkpoint`` (folder or ``None`` for a module),
            ``prompt_variant`` (the paper ablation) and ``prompt_options``.
        config: the checkpoint's ``config.json`` (``{}`` for a module), e.g. ``class_names``.
    """

    module: nn.Module
    method: str
    segmenter: str | None
    info: dict[str, Any] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)

    @property
    def flag(self) -> str:
        """The flag that takes this checkpoint (``--prompt-checkpoint``/``--recovery-checkpoint``)."""
        return PROMPT_FLAGS[self.method]


def checkpoint_method(config: dict[str, Any]) -> str | None:
    """The prompt method of a checkpoint config: ``"geomprompt"``, ``"recovery"``, or ``None``
    when it holds no prompt module (``method`` as ``geomprompt train`` writes it, else the
    registered model)."""
    if config.get("method") in PROMPT_METHODS:
        return str(config["method"])
    name = str(config.get("model", ""))
    if not name.startswith("geomprompt"):
        return None
    return "recovery" if name.startswith("geomprompt_recovery") else "geomprompt"


def prompt_variant(directory: Path | None, kwargs: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """The paper ablation a prompt checkpoint stands for, from its model options and (when the
    checkpoint sits in a training run folder) the run's ``config.yaml``.

    Returns:
        ``(name, options)``: ``"full"`` or an ablation name (``"no PromptAdapter"``, ...), and
        the options it was read from.
    """
    options: dict[str, Any] = {
        k: kwargs[k] for k in ("use_adapter", "use_lowpass", "freeze_encoder") if k in kwargs
    }
    run_cfg: dict[str, Any] = {}
    candidates = () if directory is None else (directory, directory.parent)
    for candidate in (c / "config.yaml" for c in candidates):
        if candidate.is_file():
            import yaml

            try:
                run_cfg = yaml.safe_load(candidate.read_text()) or {}
            except yaml.YAMLError:
                run_cfg = {}
            if not isinstance(run_cfg, dict):
                run_cfg = {}
            break
    for key in ("ablation", "constant_scale", "tv_weight", "l1_weight", "epochs"):
        if key in run_cfg:
            options[key] = run_cfg[key]
    if options.get("ablation"):
        return _VARIANT_NAMES.get(options["ablation"], str(options["ablation"])), options
    if options.get("freeze_encoder"):
        return _VARIANT_NAMES["frozen_vit"], options
    if options.get("use_adapter") is False:
        return _VARIANT_NAMES["no_adapter"], options
    if options.get("use_lowpass") is False:
        return _VARIANT_NAMES["no_lowpass"], options
    if options.get("constant_scale"):
        return _VARIANT_NAMES["constant_scale"], options
    if options.get("tv_weight") == 0 and options.get("l1_weight") == 0:
        return _VARIANT_NAMES["no_regularisers"], options
    return "full", options


def _method_error(what: str, found: str, wanted: str) -> PromptMethodError:
    return PromptMethodError(
        f"{what} is a {METHOD_LABELS[found]} checkpoint, not a {METHOD_LABELS[wanted]} one: "
        f"pass it as {PROMPT_FLAGS[found]}",
        found,
        wanted,
    )


def load_prompt(
    checkpoint: str | os.PathLike | nn.Module,
    method: str | None = None,
    segmenter: str | None = None,
) -> PromptCheckpoint:
    """Load a GeomPrompt / GeomPrompt-Recovery checkpoint and check what it is for.

    The one loader behind ``predict``, ``export``, ``eval``/``sweep`` and ``bench``.

    Args:
        checkpoint: a checkpoint folder, its ``model.safetensors``, a ``geomprompt train`` run
            folder, the authors' ``.pth`` file (:mod:`geomprompt.models.authors`), or an
            already built prompt module.
        method: ``"geomprompt"`` or ``"recovery"`` to insist on one (``None``: either).
        segmenter: the frozen segmenter's registered name; a checkpoint trained for another
            one is refused (``None``: no check).

    Returns:
        A :class:`PromptCheckpoint` (module in eval mode).

    Raises:
        CheckpointError: missing or unreadable checkpoint, not a prompt module, trained for
            another segmenter; :class:`PromptMethodError` (a ``CheckpointError``) for the other
            method. Messages name the flag to use.
    """
    if method is not None and method not in PROMPT_METHODS:
        raise ValueError(f"method must be one of {', '.join(PROMPT_METHODS)}, got {method!r}")
    flag = PROMPT_FLAGS[method or "geomprompt"]
    if isinstance(checkpoint, nn.Module):
        if getattr(checkpoint, "family", None) != "geomprompt":
            raise CheckpointError(f"{type(checkpoint).__name__} is not a GeomPrompt module")
        found = "recovery" if getattr(checkpoint, "is_recovery", False) else "geomprompt"
        if method is not None and found != method:
            name = getattr(checkpoint, "model_name", type(checkpoint).__name__)
            raise _method_error(f"the module {name}", found, method)
        kwargs = dict(getattr(checkpoint, "model_kwargs", {}) or {})
        variant, options = prompt_variant(None, kwargs)
        info = {"prompt_checkpoint": None, "prompt_variant": variant, "prompt_options": options}
        return PromptCheckpoint(checkpoint.eval(), found, None, info, {})
    if not Path(checkpoint).exists():
        raise CheckpointError(
            f"{flag} {checkpoint} does not exist (a checkpoint folder, its {WEIGHTS_NAME} or a "
            "`geomprompt train` run folder)"
        )
    from geomprompt.models.authors import is_authors_file, load_authors_prompt

    if is_authors_file(checkpoint):  # the authors' .pth: what it holds is read from its keys
        module, found, kwargs = load_authors_prompt(checkpoint)
        if method is not None and found != method:
            raise _method_error(str(checkpoint), found, method)
        variant, options = prompt_variant(None, kwargs)
        info = {"prompt_checkpoint": str(checkpoint), "prompt_variant": variant,
                "prompt_options": options}  # fmt: skip
        return PromptCheckpoint(module, found, None, info, {})
    directory = resolve_checkpoint_dir(checkpoint)
    config = _config_in(directory)
    found = checkpoint_method(config)
    if found is None:
        raise CheckpointError(
            f"{checkpoint} holds a {config['model']} checkpoint, not a GeomPrompt module: a "
            "segmenter's weights go to --segmenter-checkpoint; pass a checkpoint written by "
            f"`geomprompt train` as {flag}"
        )
    if method is not None and found != method:
        raise _method_error(str(checkpoint), found, method)
    trained_for = config.get("segmenter")
    if trained_for and segmenter and trained_for != segmenter:
        raise CheckpointError(
            f"{checkpoint} was trained for the frozen segmenter {trained_for}, not {segmenter}: "
            "a prompt only works with the segmenter it was trained against; pass --segmenter "
            f"{trained_for} (with its checkpoint) or a prompt trained for {segmenter}"
        )
    module = _build(directory, config, PROMPT_METHODS[found], {}).eval()
    variant, options = prompt_variant(directory, config.get("kwargs", {}))
    info = {
        "prompt_checkpoint": str(directory),
        "prompt_variant": variant,
        "prompt_options": options,
    }
    return PromptCheckpoint(module, found, trained_for or None, info, config)

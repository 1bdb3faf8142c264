"""Training configs: dataclasses whose fields are both CLI flags and YAML keys.

Defaults are the paper's recipe (REFERENCE.md section 3). ``--config FILE`` loads a YAML mapping
of field names; flags given on the command line override it; the resolved config is written into
the run folder as ``config.yaml``.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, get_origin

import yaml

ABLATIONS = ("constant_scale", "no_adapter", "no_lowpass", "no_regularisers", "frozen_vit")


def _f(default: Any, help: str, **kw: Any) -> Any:
    if isinstance(default, (list, dict, tuple)):
        return field(default_factory=lambda: type(default)(default), metadata={"help": help, **kw})
    return field(default=default, metadata={"help": help, **kw})


@dataclass
class TrainConfig:
    """Settings shared by ``train`` and ``train-segmenter``."""

    data: str = _f("", "dataset folder in the SUN RGB-D / NYUv2 layout", required=True)
    segmenter: str = _f("dformer_base", "segmenter model name (see `geomprompt models`)")
    out: str = _f("", "run folder to write", required=True)
    epochs: int = _f(300, "training epochs")
    batch_size: int = _f(2, "images per forward pass on one process")
    effective_batch: int = _f(32, "images per optimizer step over all processes (accumulation)")
    crop: str = _f("480x480", "training crop HxW (SUN 480x480, NYUv2 480x640)")
    scales: list = _f([0.5, 0.75, 1.0, 1.25, 1.5, 1.75], "random-scale choices")
    flip: bool = _f(True, "random horizontal flip")
    seed: int = _f(0, "seed of data order, augmentation and initialisation")
    warmup_epochs: float = _f(10, "linear warm-up epochs (then poly decay)")
    poly_power: float = _f(0.9, "poly decay power")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    grad_clip: float = _f(1.0, "gradient-norm clipping (0 disables)")
    loss: str = _f("ohem", "segmentation loss", choices=("ohem", "ce"))
    ohem_thresh: float = _f(0.6, "OHEM probability threshold")
    ohem_min_kept: int = _f(256, "OHEM minimum kept pixels")
    ema: bool = _f(True, "keep an EMA of the trained weights (validated and saved as best)")
    ema_rate: float = _f(0.001, "EMA update: ema.lerp_(w, rate) per optimizer step")
    amp: str = _f("none", "mixed precision", choices=("none", "bf16", "fp16"))
    device: str = _f("auto", "auto, cpu or cuda")
    workers: int = _f(2, "data-loader worker processes")
    val_split: str = _f("auto", "auto (carve from train), test (authors' choice) or a list file")
    val_fraction: float = _f(0.1, "fraction of train carved out for validation (val_split=auto)")
    val_every: int = _f(1, "validate every N epochs (and at the end)")
    checkpoint_every: int = _f(100, "also write last/ every N optimizer steps (0: epoch ends)")
    log_every: int = _f(10, "TensorBoard scalars every N optimizer steps")


@dataclass
class PromptTrainConfig(TrainConfig):
    """``geomprompt train``: GeomPrompt or GeomPrompt-Recovery against a frozen segmenter."""

    segmenter_checkpoint: str = _f("", "official file, our checkpoint or a run folder")
    method: str = _f(
        "prompt",
        "prompt (RGB only) or recovery (RGB + degraded depth)",
        choices=("prompt", "recovery"),
    )
    encoder: str = _f("vit_small_patch16_224", "timm ViT of the prompt module")
    image_size: int = _f(480, "ViT img_size (position-embedding grid)")
    input_scale: int = _f(1, "the ViT sees the RGB upsampled by this factor (small images)")
    pretrained_encoder: bool = _f(False, "timm weights for the encoder (local cache only)")
    encoder_weights: str = _f("", "a timm state-dict file to start the encoder from")
    lr_encoder: float = _f(3e-5, "learning rate of the ViT encoder")
    lr_decoder: float = _f(1e-4, "learning rate of everything else")
    tv_weight: float = _f(1e-5, "weight of TV(raw)")
    l1_weight: float = _f(5e-4, "weight of mean|delta|")
    scale_start: float = _f(15.0, "residual scale s at the first epoch")
    scale_end: float = _f(80.0, "residual scale s at the last epoch")
    constant_scale: bool = _f(False, "ablation: s = scale_end from the start")
    use_adapter: bool = _f(True, "PromptAdapter (ablation: off)")
    use_lowpass: bool = _f(True, "low-pass projection (ablation: off)")
    freeze_encoder: bool = _f(False, "ablation: frozen ViT")
    p_clean: float = _f(0.2, "recovery: probability of clean depth per image")
    severity_min: float = _f(0.1, "recovery: lowest training severity")
    severity_max: float = _f(0.9, "recovery: highest training severity")
    ablation: str = _f("", "shortcut for one paper ablation", choices=("",) + ABLATIONS)


@dataclass
class SegmenterTrainConfig(TrainConfig):
    """``geomprompt train-segmenter``: fit a DFormer / GeminiFusion to RGB-D data."""

    lr: float = _f(6e-5, "AdamW learning rate")
    loss: str = _f("ce", "segmentation loss", choices=("ohem", "ce"))
    ema: bool = _f(False, "keep an EMA of the weights")
    drop_path_rate: float = _f(-1.0, "stochastic depth (-1: the variant's default)")
    decoder_channels: int = _f(
        0,
        "decoder width: DFormer LightHam (official 512), GeminiFusion SegFormer head (256); 0: official",
    )
    depth_input: str = _f(
        "gt",
        "depth the segmenter trains and validates on: gt (RGB-D), or zeros (an RGB-only model of "
        "the same architecture, a reference for what RGB alone teaches)",
        choices=("gt", "zeros"),
    )


def apply_ablation(cfg: PromptTrainConfig) -> PromptTrainConfig:
    """Turn ``cfg.ablation`` into the switches it stands for."""
    changes = {
        "": {},
        "constant_scale": {"constant_scale": True},
        "no_adapter": {"use_adapter": False},
        "no_lowpass": {"use_lowpass": False},
        "no_regularisers": {"tv_weight": 0.0, "l1_weight": 0.0},
        "frozen_vit": {"freeze_encoder": True},
    }[cfg.ablation]
    return dataclasses.replace(cfg, **changes)


# ------------------------------------------------------------------------ flags and YAML
def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _kind(tp: Any) -> type:
    tp = {"int": int, "float": float, "str": str, "bool": bool, "list": list}.get(tp, tp)
    return get_origin(tp) or tp


def add_config_arguments(parser: argparse.ArgumentParser, cls: type[TrainConfig]) -> None:
    """One flag per field (default ``None`` = not given, so YAML values survive)."""
    parser.add_argument("--config", help="YAML file of settings (flags override it)")
    for f in fields(cls):
        kind, meta = _kind(f.type), dict(f.metadata)
        help_text = meta.get("help", "")
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        if kind is bool:
            parser.add_argument(
                _flag(f.name),
                action=argparse.BooleanOptionalAction,
                default=None,
                help=f"{help_text} (default {default})",
            )
        elif kind is list:
            parser.add_argument(
                _flag(f.name),
                type=float,
                nargs="+",
                default=None,
                help=f"{help_text} (default {default})",
            )
        else:
            parser.add_argument(
                _flag(f.name),
                type=kind,
                default=None,
                choices=meta.get("choices"),
                help=f"{help_text} (default {default!r})",
            )


def config_from_args(args: argparse.Namespace, cls: type[TrainConfig]) -> TrainConfig:
    """Defaults, then ``--config`` YAML, then flags; checks required fields and choices."""
    values: dict[str, Any] = {}
    if getattr(args, "config", None):
        values.update(load_yaml(args.config, cls))
    for f in fields(cls):
        given = getattr(args, f.name, None)
        if given is not None:
            values[f.name] = given
    cfg = cls(**values)
    for f in fields(cls):
        if f.metadata.get("required") and not getattr(cfg, f.name):
            raise ValueError(f"{_flag(f.name)} is required ({f.metadata['help']})")
        choices = f.metadata.get("choices")
        if choices and getattr(cfg, f.name) not in choices:
            raise ValueError(f"{f.name}={getattr(cfg, f.name)!r}: choose one of {choices}")
    return cfg


def load_yaml(path: str | Path, cls: type[TrainConfig]) -> dict[str, Any]:
    """Read a YAML config and check its keys against ``cls``."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file {path} does not exist")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"{path} is not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path} must hold a mapping of settings, got {type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"{path}: unknown settings {unknown}; valid ones: {sorted(known)}")
    return {k: _typed_value(path, k, v, _kind(known[k].type)) for k, v in data.items()}


def _typed_value(path: Path, key: str, value: Any, kind: type) -> Any:
    """``value`` as the field's type, or a ValueError naming the file and key.

    PyYAML reads ``3e-5`` (no dot) as a string, so numbers written that way are converted.
    """

    def bad(expected: str) -> ValueError:
        return ValueError(
            f"{path}: {key}: expected {expected}, got {value!r} ({type(value).__name__})"
        )

    if kind is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if kind in (int, float):
        if isinstance(value, bool):
            raise bad(f"a number ({kind.__name__})")
        try:
            number = float(value) if isinstance(value, str) else value
        except ValueError:
            raise bad(f"a number ({kind.__name__})") from None
        if not isinstance(number, (int, float)):
            raise bad(f"a number ({kind.__name__})")
        if kind is int:
            if not float(number).is_integer():
                raise bad("a whole number")
            return int(number)
        return float(number)
    if kind is list:
        if not isinstance(value, list):
            raise bad("a list, e.g. [0.75, 1.0, 1.25]")
        return [_typed_value(path, f"{key}[{i}]", v, float) for i, v in enumerate(value)]
    if kind is str:
        if not isinstance(value, (str, int, float)) or isinstance(value, bool):
            raise bad("a string")
        return str(value)
    return value


def dump_yaml(cfg: TrainConfig) -> str:
    return yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False)


def config_from_yaml_text(text: str, cls: type[TrainConfig]) -> TrainConfig:
    data = yaml.safe_load(text) or {}
    return cls(**{k: v for k, v in data.items() if k in {f.name for f in fields(cls)}})

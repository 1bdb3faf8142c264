"""Training configs: ``geomprompt train`` and ``geomprompt train-segmenter``.

Defaults are the paper's recipe (GeomPrompt paper, sections 3.4 and 4.1 "Implementation Details";
the authors' ``train.py`` in kja7/geomprompt): see ``docs/recipe.md``. The flags, ``--config FILE``
and the ``config.yaml`` written into every run folder come from :mod:`geomprompt.config`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from geomprompt.config import (
    RECORDED,
    data_field,
    device_field,
    option,
    out_field,
    precision_field,
    seed_field,
    segmenter_checkpoint_field,
    segmenter_field,
    workers_field,
)

__all__ = [
    "ABLATIONS",
    "PromptTrainConfig",
    "SegmenterTrainConfig",
    "TrainConfig",
    "ABLATION_SETTINGS",
    "apply_ablation",
]

ABLATIONS = ("constant_scale", "no_adapter", "no_lowpass", "no_regularisers", "frozen_vit")
_f = option


@dataclass
class TrainConfig:
    """Settings shared by ``train`` and ``train-segmenter``."""

    data: str | None = data_field()
    segmenter: str | None = segmenter_field(required=True)
    out: str | None = out_field("run folder to write")
    epochs: int = _f(300, "training epochs")
    batch_size: int = _f(2, "images per forward pass on one process")
    effective_batch: int = _f(32, "images per optimizer step over all processes (accumulation)")
    crop: str = _f("480x480", "training crop HxW (SUN 480x480, NYUv2 480x640)")
    scales: list[float] = _f([0.5, 0.75, 1.0, 1.25, 1.5, 1.75], "random-scale choices")
    flip: bool = _f(True, "random horizontal flip")
    seed: int = seed_field("seed of data order, augmentation and initialisation")
    warmup_epochs: float = _f(10, "linear warm-up epochs (then poly decay)")
    poly_power: float = _f(0.9, "poly decay power")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    grad_clip: float = _f(1.0, "gradient-norm clipping (0 disables)")
    loss: str = _f("ohem", "segmentation loss", choices=("ohem", "ce"))
    ohem_thresh: float = _f(0.6, "OHEM probability threshold")
    ohem_min_kept: int = _f(256, "OHEM minimum kept pixels")
    ema: bool = _f(True, "keep an EMA of the trained weights (validated and saved as best)")
    ema_rate: float = _f(0.001, "EMA update: ema.lerp_(w, rate) per optimizer step")
    precision: str = precision_field()
    device: str = device_field()
    workers: int = workers_field()
    val_split: str = _f("auto", "auto (carve from train), test (authors' choice) or a list file")
    val_fraction: float = _f(0.1, "fraction of train carved out for validation (val_split=auto)")
    val_every: int = _f(1, "validate every N epochs (and at the end)")
    checkpoint_every: int = _f(100, "also write last/ every N optimizer steps (0: epoch ends)")
    log_every: int = _f(10, "TensorBoard scalars every N optimizer steps")

    def check(self) -> None:
        """Ranges of the shared settings (called by :func:`geomprompt.config.check_config`)."""
        from geomprompt import checks as c

        c.at_least(self, 1, "epochs", "batch_size", "effective_batch", "val_every", "log_every")
        c.at_least(self, 0, "seed", "workers", "checkpoint_every", "ohem_min_kept")
        c.at_least(self, 0, "warmup_epochs", "poly_power", "weight_decay", "grad_clip")
        c.hw(self, "crop")
        c.positive(self, "scales")
        if not self.scales:
            raise ValueError("--scales: expected at least one positive scale, e.g. 1.0")
        c.in_range(self, 0, 1, "ohem_thresh", "ema_rate", open_low=True)
        if self.val_split == "auto" and not 0 < self.val_fraction < 1:
            raise ValueError(
                f"--val-fraction {self.val_fraction}: expected a fraction in (0, 1) of the train "
                "split to validate on (with --val-split auto), e.g. 0.1"
            )


@dataclass
class PromptTrainConfig(TrainConfig):
    """``geomprompt train``: GeomPrompt or GeomPrompt-Recovery against a frozen segmenter."""

    segmenter: str | None = segmenter_field(help=RECORDED)
    segmenter_checkpoint: str | None = segmenter_checkpoint_field(required=True)
    method: str = _f(
        "geomprompt",
        "geomprompt (RGB only) or recovery (RGB + degraded depth)",
        choices=("geomprompt", "recovery"),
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
    keep_weight: float = _f(
        0.0, "recovery: weight of mean|correction|/255 on the clean images (0: the paper's loss)"
    )
    distill_weight: float = _f(
        0.0,
        "weight of T^2 * KL(segmenter with real depth || segmenter with the prompt) at "
        "temperature T over the labelled pixels (0: the paper's loss, no teacher pass)",
    )
    distill_temperature: float = _f(1.0, "temperature T of the distillation term (> 0)")
    ablation: str = _f("", "shortcut for one paper ablation", choices=("",) + ABLATIONS)

    def check(self) -> None:
        from geomprompt import checks as c

        super().check()
        c.positive(self, "lr_encoder", "lr_decoder", "scale_start", "scale_end")
        c.in_range(self, 0, 1, "lr_encoder", "lr_decoder", open_low=True)
        _check_ablation(self)
        c.at_least(self, 0, "tv_weight", "l1_weight", "keep_weight", "distill_weight")
        c.positive(self, "distill_temperature")
        if self.keep_weight > 0 and self.method != "recovery":
            raise ValueError(
                f"--keep-weight {self.keep_weight} weighs Recovery's correction of clean depth; "
                "it needs --method recovery (GeomPrompt has no depth to keep)"
            )
        _check_recovery_only(self)
        c.at_least(self, 1, "input_scale")
        c.at_least(self, 16, "image_size")
        c.in_range(self, 0, 1, "p_clean", "severity_min", "severity_max")
        if self.severity_min > self.severity_max:
            raise ValueError(
                f"--severity-min {self.severity_min} is above --severity-max "
                f"{self.severity_max}: expected min <= max"
            )


@dataclass
class SegmenterTrainConfig(TrainConfig):
    """``geomprompt train-segmenter``: fit a DFormer, DFormerv2 or GeminiFusion to RGB-D data."""

    lr: float = _f(6e-5, "AdamW learning rate")
    loss: str = _f("ce", "segmentation loss", choices=("ohem", "ce"))
    ema: bool = _f(False, "keep an EMA of the weights")
    drop_path_rate: float = _f(-1.0, "stochastic depth (-1: the variant's default)")
    decoder_channels: int = _f(
        0,
        "decoder width: DFormer LightHam (official 512), GeminiFusion SegFormer head (256); 0: official",
    )
    depth_prior_weight: float = _f(
        1.0,
        "DFormerv2 only: initial weight of the depth distance in every block's geometry prior "
        "(official 1; larger makes attention follow depth from the first step)",
    )
    depth_input: str = _f(
        "gt",
        "depth the segmenter trains and validates on: gt (RGB-D), or zeros (an RGB-only model of "
        "the same architecture, a reference for what RGB alone teaches)",
        choices=("gt", "zeros"),
    )
    modality_dropout: float = _f(
        0.0,
        "share of the training images whose depth is replaced by the missing-depth input "
        "(zeros), drawn anew each epoch from --seed; 0 trains the plain RGB-D model",
    )
    init_checkpoint: str | None = _f(
        None,
        "start from these segmenter weights (an official file, one of our checkpoints or a "
        "train-segmenter run folder) instead of a random initialisation: fine-tuning",
    )

    def check(self) -> None:
        from geomprompt import checks as c

        super().check()
        c.positive(self, "lr")
        c.in_range(self, 0, 1, "lr", open_low=True)
        c.at_least(self, 0, "decoder_channels")
        c.positive(self, "depth_prior_weight")
        c.in_range(self, 0, 1, "modality_dropout")
        if self.modality_dropout > 0 and self.depth_input == "zeros":
            raise ValueError(
                f"--modality-dropout {self.modality_dropout}: --depth-input zeros already "
                "replaces the depth of every image; drop one of the two flags"
            )
        if self.init_checkpoint:
            set_here = [
                f
                for f, default in (("decoder_channels", 0), ("depth_prior_weight", 1.0))
                if getattr(self, f) != default
            ]
            if set_here:
                raise ValueError(
                    f"--init-checkpoint {self.init_checkpoint} gives the architecture; drop "
                    + ", ".join("--" + f.replace("_", "-") for f in set_here)
                )
        if self.depth_prior_weight != 1.0 and not self.segmenter.startswith("dformerv2"):
            raise ValueError(
                f"--depth-prior-weight {self.depth_prior_weight}: only DFormerv2 has a geometry "
                f"prior, --segmenter {self.segmenter} has none: drop the flag (or leave it at 1)"
            )
        if self.drop_path_rate != -1 and not 0 <= self.drop_path_rate < 1:
            raise ValueError(
                f"--drop-path-rate {self.drop_path_rate}: expected a rate in [0, 1), or -1 for "
                "the variant's default"
            )


#: The switches each ``--ablation`` stands for.
ABLATION_SETTINGS: dict[str, dict[str, Any]] = {
    "": {},
    "constant_scale": {"constant_scale": True},
    "no_adapter": {"use_adapter": False},
    "no_lowpass": {"use_lowpass": False},
    "no_regularisers": {"tv_weight": 0.0, "l1_weight": 0.0},
    "frozen_vit": {"freeze_encoder": True},
}


def _check_recovery_only(cfg: PromptTrainConfig) -> None:
    """A setting of Recovery's corruption sampling given away from its default (a flag or a
    ``--config`` key) with ``--method geomprompt``, which trains on RGB alone and would ignore
    it, is an error."""
    from geomprompt.config import flag, given

    if cfg.method == "recovery":
        return
    defaults = {f.name: f.default for f in dataclasses.fields(cfg)}
    for name in ("p_clean", "severity_min", "severity_max"):
        if name in given(cfg) and getattr(cfg, name) != defaults[name]:
            raise ValueError(
                f"{flag(name)} {getattr(cfg, name)} sets how Recovery's training depth is "
                f"corrupted; --method {cfg.method} trains on RGB alone and never reads it: add "
                "--method recovery, or drop the flag"
            )


def _check_ablation(cfg: PromptTrainConfig) -> None:
    """A flag given explicitly (or in ``--config``) that ``--ablation`` would override with
    another value is an error naming both."""
    from geomprompt.config import flag, given

    for name, value in ABLATION_SETTINGS[cfg.ablation].items():
        if name in given(cfg) and getattr(cfg, name) != value:
            shown = getattr(cfg, name)
            text = (
                (flag(name) if shown else "--no-" + flag(name)[2:])
                if isinstance(shown, bool)
                else f"{flag(name)} {shown}"
            )
            raise ValueError(
                f"--ablation {cfg.ablation} sets {flag(name)} to {value}, but {text} was given: "
                "drop one of the two"
            )


def apply_ablation(cfg: PromptTrainConfig) -> PromptTrainConfig:
    """Turn ``cfg.ablation`` into the switches it stands for."""
    return dataclasses.replace(cfg, **ABLATION_SETTINGS[cfg.ablation])

"""``geomprompt train`` and ``geomprompt train-segmenter``.

Both run under ``torchrun --nproc_per_node=N -m geomprompt train ...`` unchanged.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from geomprompt.config import add_config_arguments, check_config, config_from_args, own_output
from geomprompt.training.config import (
    PromptTrainConfig,
    SegmenterTrainConfig,
    TrainConfig,
    apply_ablation,
)


def _add_run_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--resume", action="store_true", help="continue the run in --out from last/")
    p.add_argument("--force", action="store_true", help="start over in an existing --out")


def _add_prompt(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, PromptTrainConfig)
    _add_run_flags(p)


def _add_segmenter(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, SegmenterTrainConfig)
    _add_run_flags(p)


#: What a run folder holds before its first checkpoint: such a run may simply start again.
_BEFORE_FIRST_CHECKPOINT = {"config.yaml", "tb", ".last.tmp", ".best.tmp"}


def _restartable(out: str | None, resume: bool, force: bool) -> bool:
    """Whether ``out`` holds a run that stopped before writing any checkpoint (only its
    ``config.yaml`` and logs): nothing would be lost by starting it over without ``--force``."""
    run = Path(str(out))
    if resume or force or not run.is_dir():
        return False
    names = {p.name for p in run.iterdir()}
    return "config.yaml" in names and names <= _BEFORE_FIRST_CHECKPOINT


def _check_run(cfg: TrainConfig, command: str, resume: bool, force: bool) -> bool:
    """The checks of a training run before any model is built; returns ``force`` (``True``
    for a run folder that holds no checkpoint yet, with a note)."""
    from geomprompt import checks
    from geomprompt.data import RGBDDataset

    check_config(cfg)
    own_output(cfg)  # what the command line checked, for library calls too
    if isinstance(cfg, PromptTrainConfig):
        checks.checkpoints_in_use(cfg, command)
        checks.segmenter_of(cfg)
    _check_segmenter(cfg.segmenter)
    checks.output_folder("--out", cfg.out)
    if _restartable(cfg.out, resume, force):
        if os.environ.get("RANK", "0") == "0":
            print(
                f"geomprompt {command}: {cfg.out} holds a run that stopped before its first "
                "checkpoint (config.yaml, no last/ or best/): starting it again"
            )
        force = True
    if resume:
        _check_resume(cfg, force)
    if cfg.data is not None and not resume:
        entries = RGBDDataset(cfg.data, "train").entries
        if entries:
            checks.scales_fit(cfg.scales, entries[0].rgb)
        if cfg.val_split != "auto":  # its list is read now, not after the run folder is made
            RGBDDataset(cfg.data, cfg.val_split)
        note = checks.crop_note(checks.hw(cfg, "crop"), cfg.scales, (e.rgb for e in entries))
        if note:
            checks.warn(command, note)
    return force


def _check_segmenter(name: str | None) -> None:
    """``--segmenter`` names a registered segmenter (DFormer, DFormerv2 or GeminiFusion)."""
    from geomprompt.models import list_models
    from geomprompt.models.segmenter import SEGMENTER_FAMILIES

    names = [n for n in list_models() if n.split("_")[0] in SEGMENTER_FAMILIES]
    if name not in names:
        import difflib

        close = difflib.get_close_matches(str(name), names, n=3, cutoff=0.5) or names[:3]
        raise ValueError(
            f"--segmenter {name} is not a segmenter; expected a registered DFormer, DFormerv2 "
            f"or GeminiFusion name (`geomprompt models`), e.g. {', '.join(close)}"
        )


#: Settings a resumed run may change: how long it trains, where and how fast it runs, how
#: often it reports.
RESUME_MAY_CHANGE = (
    "out",
    "epochs",
    "device",
    "workers",
    "precision",
    "log_every",
    "checkpoint_every",
)


def _check_resume(cfg: TrainConfig, force: bool) -> None:
    """``--resume`` continues the run in ``cfg.out`` with the settings it was started with:
    other settings (but :data:`RESUME_MAY_CHANGE`) are an error unless ``force``."""
    from geomprompt.config import config_differences

    written = Path(str(cfg.out)) / "config.yaml"
    if isinstance(cfg, PromptTrainConfig):
        cfg = apply_ablation(cfg)  # what the run wrote
    changed = config_differences(written, cfg, RESUME_MAY_CHANGE)
    if changed and not force:
        raise ValueError(
            f"--resume: {cfg.out} was started with other settings ({'; '.join(changed)}): "
            f"resume with its own (--config {written} --resume), or add --force to go on with "
            "these"
        )


def _check_encoder(cfg: PromptTrainConfig) -> None:
    """``--encoder`` is a timm /16 ViT and ``--encoder-weights`` a state dict of it, checked
    before the segmenter and the data are loaded."""
    import difflib

    import timm
    from timm.models import get_arch_name

    vits = timm.list_models(module=["vision_transformer", "deit"])
    ours = [n for n in vits if "patch16" in n]
    arch = get_arch_name(cfg.encoder)
    if arch not in vits or "patch16" not in arch:
        close = difflib.get_close_matches(arch, ours, n=3, cutoff=0.5) or ["vit_small_patch16_224"]
        what = "has another patch size than 16" if arch in vits else "is not a timm ViT"
        raise ValueError(
            f"--encoder {cfg.encoder} {what}; expected a timm /16 ViT name "
            f"(timm.list_models('vit_*patch16*')), e.g. {', '.join(close)}"
        )
    if cfg.encoder_weights:
        _check_encoder_weights(cfg.encoder_weights, cfg.encoder, cfg.image_size)
    elif cfg.pretrained_encoder:
        _check_cached_encoder(cfg.encoder)


def _check_cached_encoder(encoder: str) -> None:
    """``--pretrained-encoder`` without ``--encoder-weights``: the timm weights of ``encoder``
    are in the local cache, else a ``ValueError`` naming the flags (nothing is downloaded)."""
    import timm

    from geomprompt.models.geomprompt import _cached_timm_weights

    if _cached_timm_weights(encoder) is None:
        pcfg = timm.models.get_pretrained_cfg(encoder)
        repo = getattr(pcfg, "hf_hub_id", None) or f"timm/{encoder}"
        raise ValueError(
            f"--pretrained-encoder: no local timm weights for --encoder {encoder}, and nothing "
            f"is downloaded: put them in the Hugging Face cache (`huggingface-cli download {repo}` "
            "on a machine with network, then copy ~/.cache/huggingface), or pass "
            "--encoder-weights FILE (a timm state dict), or drop --pretrained-encoder"
        )


def _check_encoder_weights(path: str, encoder: str, image_size: int) -> None:
    import timm
    import torch

    file = Path(path)
    expected = f"a timm state dict of {encoder} (its model.safetensors or pytorch_model.bin)"
    if not file.is_file():
        raise FileNotFoundError(f"--encoder-weights {file} does not exist; expected {expected}")
    try:
        if file.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(file))
        else:
            state = torch.load(file, map_location="cpu", weights_only=True)
    except Exception as err:  # damaged file, pickled objects, not a torch file ...
        from geomprompt.models.official import torch_load_failure

        reason = torch_load_failure(err)
        raise ValueError(
            f"--encoder-weights {file} cannot be read as a state dict ({reason}); expected "
            f"{expected}, saved with torch.save(model.state_dict()) or safetensors"
        ) from None
    for key in ("state_dict", "model"):
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise ValueError(f"--encoder-weights {file} holds no dict of tensors; expected {expected}")
    keys = {k.removeprefix("module.") for k in state}
    with torch.device("meta"):
        vit = timm.create_model(
            encoder, num_classes=0, global_pool="", img_size=image_size, dynamic_img_size=True
        )
    own = list(vit.state_dict())
    missing = [k for k in own if k not in keys]
    if missing:
        raise ValueError(
            f"--encoder-weights {file} is not a state dict of {encoder}: {len(missing)} of its "
            f"{len(own)} tensors are missing (e.g. {', '.join(missing[:3])}); expected {expected}"
        )


def train_prompt(cfg: PromptTrainConfig, resume: bool = False, force: bool = False) -> dict:
    """Train GeomPrompt / GeomPrompt-Recovery; returns the run summary."""
    from geomprompt.training.loop import fit
    from geomprompt.training.tasks import PromptTask

    force = _check_run(cfg, "train", resume, force)  # with the checkpoints and --segmenter
    _check_encoder(cfg)
    return fit(PromptTask(), apply_ablation(cfg), resume=resume, force=force)


def train_segmenter(cfg: SegmenterTrainConfig, resume: bool = False, force: bool = False) -> dict:
    """Train a DFormer, DFormerv2 or GeminiFusion on RGB-D data; returns the run summary."""
    from geomprompt.training.loop import fit
    from geomprompt.training.tasks import SegmenterTask

    force = _check_run(cfg, "train-segmenter", resume, force)
    return fit(SegmenterTask(), cfg, resume=resume, force=force)


def _run_prompt(args: argparse.Namespace) -> int:
    train_prompt(config_from_args(args, PromptTrainConfig), args.resume, args.force)
    return 0


def _run_segmenter(args: argparse.Namespace) -> int:
    train_segmenter(config_from_args(args, SegmenterTrainConfig), args.resume, args.force)
    return 0


def _add_warm_start(p: argparse.ArgumentParser) -> None:
    from geomprompt.training.warm_start import WarmStartConfig

    add_config_arguments(p, WarmStartConfig)
    p.add_argument("--force", action="store_true", help="replace an existing --out file")


def _run_warm_start(args: argparse.Namespace) -> int:
    from geomprompt.training.warm_start import WarmStartConfig, pretrain_encoder

    pretrain_encoder(config_from_args(args, WarmStartConfig), force=args.force)
    return 0


COMMANDS = {
    "train": (
        "train GeomPrompt or GeomPrompt-Recovery against a frozen segmenter",
        _add_prompt,
        _run_prompt,
    ),
    "train-segmenter": (
        "train a DFormer, DFormerv2 or GeminiFusion segmenter on RGB-D data",
        _add_segmenter,
        _run_segmenter,
    ),
    "pretrain-encoder": (
        "pretrain a prompt module's ViT on a dataset's depth (a warm start for --encoder-weights)",
        _add_warm_start,
        _run_warm_start,
    ),
}

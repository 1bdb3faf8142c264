"""What is trained: a prompt module against a frozen segmenter, or a segmenter itself.

A task builds the datasets and the trainable module, names the parameter groups, computes the
training loss of a batch and the validation confusion matrix; :func:`geomprompt.training.loop.fit`
does the rest.
"""

from __future__ import annotations

import abc
import warnings
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.data import Dataset

from geomprompt import runtime as D
from geomprompt.constants import IGNORE_INDEX
from geomprompt.data.transforms import pad_to_multiple
from geomprompt.training.config import PromptTrainConfig, SegmenterTrainConfig, TrainConfig
from geomprompt.training.losses import distill_loss, keep_loss, ohem_cross_entropy, prompt_loss
from geomprompt.training.schedule import residual_scale
from geomprompt.utils import parse_hw

#: Extra entry of the seed of the modality-dropout draws: their own stream, apart from the
#: augmentation's ``(seed, epoch, index)``.
_DROPOUT_STREAM = 1


# ----------------------------------------------------------------------------- data
def depth_dropped(seed: int, epoch: int, index: int, share: float) -> bool:
    """Whether image ``index`` trains without its depth in ``epoch`` (``--modality-dropout``).

    The draw depends only on ``(seed, epoch, index)`` through a generator of its own, so a
    resumed run repeats it exactly; ``share == 0`` draws nothing.

    Args:
        seed: the run's seed.
        epoch: 0-based training epoch.
        index: the image's index in the dataset's train list (``sample["index"]``).
        share: probability in ``[0, 1]`` that the depth is dropped.
    """
    if share <= 0:
        return False
    rng = np.random.default_rng([seed, epoch, index, _DROPOUT_STREAM])
    return bool(rng.random() < share)


class TrainView(Dataset):
    """Training samples of one epoch: augmentation (and, for Recovery, corruption) seeded by
    ``(seed, epoch, index)``, so the same index in the same epoch always gives the same sample.

    With ``depth_dropout > 0`` the depth of the images :func:`depth_dropped` picks is replaced
    by the missing-depth input (all zeros, ``depth`` and ``depth_u8``)."""

    def __init__(
        self,
        base: Dataset,
        transform,
        seed: int,
        epoch: int,
        corrupter=None,
        depth_dropout: float = 0.0,
    ) -> None:
        self.base, self.transform, self.seed, self.epoch = base, transform, seed, epoch
        self.corrupter, self.depth_dropout = corrupter, depth_dropout

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> dict[str, Any]:
        rng = np.random.default_rng([self.seed, self.epoch, i])
        item = self.transform(self.base[i], rng)
        if depth_dropped(self.seed, self.epoch, int(item["index"]), self.depth_dropout):
            item["depth"] = torch.zeros_like(item["depth"])
            item["depth_u8"] = torch.zeros_like(item["depth_u8"])
        if self.corrupter is not None:
            d = item["depth_u8"]
            d = d.numpy() if isinstance(d, Tensor) else np.asarray(d)
            broken, spec = self.corrupter(d, rng)
            item["depth_broken"] = torch.from_numpy(np.ascontiguousarray(broken)).float()[None]
            item["depth_clean"] = spec.name is None
        return item


class Subset(Dataset):
    """Some samples of an :class:`~geomprompt.data.RGBDDataset`, keeping its class names."""

    def __init__(self, base, indices: list[int]) -> None:
        self.base, self.indices = base, list(indices)
        self.classes = base.classes

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.base[self.indices[i]]


def split_train_val(cfg: TrainConfig):
    """``(train, val)`` datasets as ``cfg.val_split`` asks (raw samples, no transform); the
    validation labels are read once here, so a bad one stops the run before its first
    epoch, not after it."""
    train, val = _split(cfg)
    _check_labels(val)
    return train, val


def _check_labels(dataset) -> None:
    """Read every label map of ``dataset`` (an ``RGBDDataset`` or a :class:`Subset` of one):
    a value above the class count raises the dataset's error naming the file."""
    from geomprompt.data.dataset import load_label

    base, indices = (
        (dataset.base, dataset.indices)
        if isinstance(dataset, Subset)
        else (dataset, range(len(dataset)))
    )
    for i in indices:
        load_label(base.entries[i].label, base.num_classes, base._class_source)


def _split(cfg: TrainConfig):
    from geomprompt.data import RGBDDataset

    full = RGBDDataset(cfg.data, "train")
    if cfg.val_split == "test":
        warnings.warn(
            "validating on the test split (the authors' choice): the best checkpoint is then "
            "picked on test data; use --val-split auto for a held-out split",
            stacklevel=3,
        )
        return full, RGBDDataset(cfg.data, "test")
    if cfg.val_split != "auto":
        return full, RGBDDataset(cfg.data, cfg.val_split)
    n = len(full)
    n_val = max(1, int(round(cfg.val_fraction * n)))
    if n_val >= n:
        raise ValueError(
            f"{cfg.data}: train split has {n} images, too few to carve a validation set"
        )
    perm = np.random.default_rng(cfg.seed).permutation(n)
    return Subset(full, sorted(perm[n_val:].tolist())), Subset(full, sorted(perm[:n_val].tolist()))


def _train_transform(cfg: TrainConfig):
    from geomprompt.data import TrainTransform

    return TrainTransform(crop=parse_hw(cfg.crop), scales=tuple(cfg.scales), flip=cfg.flip)


@torch.no_grad()
def validate_confusion(predict, val_set, device, info, num_classes: int) -> Tensor:
    """Sum over this process's share of ``val_set`` (every ``world``-th image, none twice) of the
    confusion matrix of ``predict(rgb, depth_u8, index) -> logits`` at native size."""
    from geomprompt.data import EvalTransform
    from geomprompt.evaluation.metrics import confusion_matrix

    transform = EvalTransform("single")
    cm = torch.zeros(num_classes, num_classes, dtype=torch.long)
    for i in range(info.rank, len(val_set), info.world_size):
        item = transform(val_set[i])
        rgb = item["rgb"][None].to(device)
        depth = item["depth"][None].to(device)
        logits = predict(rgb, depth, i)
        cm += confusion_matrix(logits.argmax(1)[0].cpu(), item["label"], num_classes)
    return D.all_reduce_sum(cm.to(device)).cpu()


# --------------------------------------------------------------------------- tasks
class Task(abc.ABC):
    """What :func:`~geomprompt.training.loop.fit` trains: the methods the loop calls.

    The loop calls :meth:`build` once, then per epoch :meth:`on_epoch` and :meth:`train_view`,
    per micro-batch :meth:`loss`, and at validation :meth:`validate` (which uses
    :meth:`predict`); it saves :meth:`saveable` with :meth:`metadata` and logs :meth:`scalars`.
    """

    #: The trainable module (set by :meth:`build`).
    module: nn.Module
    num_classes: int

    @abc.abstractmethod
    def build(self, cfg: TrainConfig, device: torch.device, info: Any) -> tuple[Dataset, Dataset]:
        """Build :attr:`module` on ``device``; return the (train, validation) datasets."""

    @abc.abstractmethod
    def param_groups(self, cfg: TrainConfig) -> list[dict[str, Any]]:
        """AdamW parameter groups (each with its ``lr``)."""

    @abc.abstractmethod
    def train_view(self, train: Dataset, epoch: int) -> Dataset:
        """The training samples of ``epoch`` (augmentation seeded per epoch and index)."""

    @abc.abstractmethod
    def loss(
        self, net: nn.Module, batch: dict[str, Any], device: torch.device, cfg: TrainConfig
    ) -> tuple[Tensor, dict[str, float]]:
        """``(loss to back-propagate, scalars to log)`` of one micro-batch."""

    @abc.abstractmethod
    def predict(self, model: nn.Module, rgb: Tensor, depth: Tensor, index: int) -> Tensor:
        """Validation logits ``(1,K,H,W)`` of one image (``depth`` on the 8-bit scale)."""

    @abc.abstractmethod
    def metadata(self, cfg: TrainConfig) -> dict[str, Any]:
        """What the checkpoint's ``config.json`` records besides the model."""

    def scalars(self) -> dict[str, float]:
        """Extra scalars logged every ``log_every`` steps."""
        return {}

    def on_epoch(self, epoch: int, cfg: TrainConfig, modules: list[nn.Module]) -> None:  # noqa: B027
        """Called at the start of every epoch with the module (and its EMA)."""

    def saveable(self, module: nn.Module) -> nn.Module:
        """The part of ``module`` a checkpoint holds."""
        return module

    def validate(self, model, val_set, device, info, cfg) -> dict[str, Any]:
        from geomprompt.evaluation.metrics import metrics_from_confusion

        model.eval()
        cm = validate_confusion(
            lambda rgb, depth, i: self.predict(model, rgb, depth, i),
            val_set,
            device,
            info,
            self.num_classes,
        )
        return metrics_from_confusion(cm)

    def _seg_loss(self, logits: Tensor, label: Tensor, cfg: TrainConfig) -> Tensor:
        if cfg.loss == "ohem":
            return ohem_cross_entropy(logits, label, cfg.ohem_thresh, cfg.ohem_min_kept)
        return F.cross_entropy(logits, label, ignore_index=IGNORE_INDEX)


def _set_depth_prior_weight(model: nn.Module, value: float) -> None:
    """Start every DFormerv2 geometry prior's depth weight (``weight[1]``) at ``value``."""
    from geomprompt.models.geometry_attention import GeoPriorGen

    priors = [m for m in model.modules() if isinstance(m, GeoPriorGen)]
    if not priors:
        raise ValueError(
            f"--depth-prior-weight {value}: {type(model).__name__} has no geometry prior "
            "(only DFormerv2 has one): drop the flag"
        )
    with torch.no_grad():
        for prior in priors:
            prior.weight[1].fill_(value)


def _initial_segmenter(cfg: SegmenterTrainConfig, kwargs: dict[str, Any]) -> nn.Module:
    """``--init-checkpoint``'s segmenter, checked against the dataset's class count."""
    from pathlib import Path

    from geomprompt.models.official import load_segmenter_model

    if not Path(cfg.init_checkpoint).exists():
        raise FileNotFoundError(
            f"--init-checkpoint {cfg.init_checkpoint} does not exist (an official segmenter "
            "file, one of our checkpoints or a train-segmenter run folder)"
        )
    model = load_segmenter_model(cfg.segmenter, cfg.init_checkpoint)
    if int(model.num_classes) != kwargs["num_classes"]:
        raise ValueError(
            f"--init-checkpoint {cfg.init_checkpoint} predicts {model.num_classes} classes but "
            f"{cfg.data} has {kwargs['num_classes']}: start from a model of this dataset"
        )
    return model


class SegmenterTask(Task):
    """Train a DFormer, DFormerv2 or GeminiFusion on RGB + GT depth (``train-segmenter``);
    with ``--modality-dropout P`` a share ``P`` of the training images per epoch comes without
    its depth (:class:`TrainView`), validation always with it."""

    def build(self, cfg: SegmenterTrainConfig, device, info):
        from geomprompt.models import create_model
        from geomprompt.models.segmenter import FrozenSegmenter

        train, val = split_train_val(cfg)
        self.num_classes = train.num_classes
        self.class_names = train.classes
        kwargs: dict[str, Any] = {"num_classes": self.num_classes}
        if cfg.drop_path_rate >= 0:
            kwargs["drop_path_rate"] = cfg.drop_path_rate
        if cfg.decoder_channels:
            kwargs["decoder_channels"] = cfg.decoder_channels
        if cfg.init_checkpoint:
            model = _initial_segmenter(cfg, kwargs)
        else:
            model = create_model(cfg.segmenter, **kwargs)
        if cfg.depth_prior_weight != 1.0:
            _set_depth_prior_weight(model, cfg.depth_prior_weight)
        self.module = FrozenSegmenter(model, freeze=False).to(device)
        self.transform = _train_transform(cfg)
        self.seed = cfg.seed
        self.depth_input = cfg.depth_input
        self.modality_dropout = cfg.modality_dropout
        return train, val

    def train_view(self, train, epoch):
        return TrainView(
            train, self.transform, self.seed, epoch, depth_dropout=self.modality_dropout
        )

    def _depth(self, depth: Tensor) -> Tensor:
        """The depth the segmenter sees: GT, or all zeros for an RGB-only model."""
        return torch.zeros_like(depth) if self.depth_input == "zeros" else depth

    def param_groups(self, cfg: SegmenterTrainConfig):
        return [{"params": [p for p in self.module.parameters() if p.requires_grad], "lr": cfg.lr}]

    def saveable(self, module: nn.Module) -> nn.Module:
        return module.model

    def metadata(self, cfg) -> dict[str, Any]:
        return {
            "task": "segmenter",
            "class_names": list(self.class_names),
            "depth_input": cfg.depth_input,
            "modality_dropout": cfg.modality_dropout,
            "init_checkpoint": str(cfg.init_checkpoint) if cfg.init_checkpoint else None,
            # the depth it was trained on: the datasets' 8-bit per-image min-max, near = 0
            "depth_encoding": "minmax8",
        }

    def loss(self, net, batch, device, cfg):
        rgb, depth = batch["rgb"].to(device), self._depth(batch["depth"].to(device))
        label = batch["label"].to(device)
        outputs = net(rgb, depth=depth, all_outputs=True)
        loss = sum(self._seg_loss(o.float(), label, cfg) for o in outputs) / len(outputs)
        return loss, {"loss": loss.detach()}

    def predict(self, model, rgb, depth, index):
        h, w = rgb.shape[-2:]
        logits = model(pad_to_multiple(rgb), depth=pad_to_multiple(self._depth(depth)))
        return logits[..., :h, :w]


class PromptTask(Task):
    """Train GeomPrompt / GeomPrompt-Recovery against a frozen segmenter (``train``)."""

    def build(self, cfg: PromptTrainConfig, device, info):
        from geomprompt.models import create_model
        from geomprompt.models.fingerprint import weights_fingerprint
        from geomprompt.models.official import load_segmenter_model
        from geomprompt.models.segmenter import FrozenSegmenter

        if not cfg.segmenter_checkpoint:
            raise ValueError(
                "--segmenter-checkpoint is required: the frozen segmenter's weights (an official "
                "file, one of our checkpoints, or a `train-segmenter` run folder)"
            )
        train, val = split_train_val(cfg)
        self.num_classes, self.class_names = train.num_classes, train.classes
        seg = load_segmenter_model(cfg.segmenter, cfg.segmenter_checkpoint)
        self.segmenter_weights = weights_fingerprint(cfg.segmenter_checkpoint)
        if seg.num_classes != self.num_classes:
            raise ValueError(
                f"{cfg.segmenter_checkpoint} predicts {seg.num_classes} classes but {cfg.data} "
                f"has {self.num_classes}: train the prompt on the segmenter's dataset"
            )
        self.segmenter = FrozenSegmenter(seg, freeze=True).to(device)
        recovery = cfg.method == "recovery"
        name = "geomprompt_recovery_vits16" if recovery else "geomprompt_vits16"
        self.module = create_model(
            name,
            pretrained=cfg.pretrained_encoder or bool(cfg.encoder_weights),
            pretrained_file=cfg.encoder_weights or None,
            encoder=cfg.encoder,
            image_size=cfg.image_size,
            input_scale=cfg.input_scale,
            scale_size=max(parse_hw(cfg.crop)) if cfg.input_scale > 1 else None,
            residual_scale=cfg.scale_start,
            use_adapter=cfg.use_adapter,
            use_lowpass=cfg.use_lowpass,
            freeze_encoder=cfg.freeze_encoder,
        ).to(device)
        self.recovery = recovery
        self.transform = _train_transform(cfg)
        self.corrupter = None
        if recovery:
            from geomprompt.corruptions import CorruptionSampler

            sampler = CorruptionSampler(
                p_clean=cfg.p_clean, severity_range=(cfg.severity_min, cfg.severity_max)
            )
            self.corrupter = sampler
        self.seed = cfg.seed
        self._scale = cfg.scale_start
        return train, val

    def train_view(self, train, epoch):
        return TrainView(train, self.transform, self.seed, epoch, self.corrupter)

    def param_groups(self, cfg: PromptTrainConfig):
        enc, rest = [], []
        for name, p in self.module.named_parameters():
            if p.requires_grad:
                (enc if name.startswith("encoder.") else rest).append(p)
        groups = [{"params": rest, "lr": cfg.lr_decoder}]
        if enc:
            groups.insert(0, {"params": enc, "lr": cfg.lr_encoder})
        return groups

    def on_epoch(self, epoch, cfg: PromptTrainConfig, modules):
        s = (
            cfg.scale_end
            if cfg.constant_scale
            else residual_scale(epoch, cfg.epochs, cfg.scale_start, cfg.scale_end)
        )
        self._scale = s
        for m in modules:
            m.set_residual_scale(s)

    def scalars(self) -> dict[str, float]:
        return {"residual_scale": self._scale}

    def metadata(self, cfg: PromptTrainConfig) -> dict[str, Any]:
        return {
            "method": cfg.method,
            "segmenter": cfg.segmenter,
            "segmenter_checkpoint": str(cfg.segmenter_checkpoint),
            "segmenter_weights": self.segmenter_weights,
            "class_names": list(self.class_names),
            "distill_weight": cfg.distill_weight,
            "distill_temperature": cfg.distill_temperature,
        }

    def _prompt(self, net, rgb: Tensor, depth_u8: Tensor | None):
        if not self.recovery:
            return net(rgb)
        return net(rgb, self.module.normalise_depth(depth_u8))

    def loss(self, net, batch, device, cfg: PromptTrainConfig):
        rgb, label = batch["rgb"].to(device), batch["label"].to(device)
        depth = batch["depth_broken"].to(device) if self.recovery else None
        prompt, delta, raw = self._prompt(net, rgb, depth)
        logits = self.segmenter(rgb, prompt=prompt)
        total, parts = prompt_loss(
            logits.float(),
            label,
            raw.float(),
            delta.float(),
            tv_weight=cfg.tv_weight,
            l1_weight=cfg.l1_weight,
            ohem=cfg.loss == "ohem",
            thresh=cfg.ohem_thresh,
            min_kept=cfg.ohem_min_kept,
        )
        if self.recovery and cfg.keep_weight > 0:
            keep = keep_loss(raw.float(), depth, batch["depth_clean"].to(device))
            total = total + cfg.keep_weight * keep
            parts = {**parts, "keep": keep}
        if cfg.distill_weight > 0:
            with torch.no_grad():  # the teacher: the same frozen segmenter with the real depth
                teacher = self.segmenter(rgb, depth=batch["depth"].to(device))
            distill = distill_loss(logits.float(), teacher.float(), label, cfg.distill_temperature)
            total = total + cfg.distill_weight * distill
            parts = {**parts, "distill": distill}
        return total, {"loss": total.detach(), **{k: v.detach() for k, v in parts.items()}}

    def predict(self, model, rgb, depth, index):
        h, w = rgb.shape[-2:]
        rgb_p = pad_to_multiple(rgb)
        if self.recovery:
            from geomprompt.corruptions import corrupt, eval_rng, list_corruptions

            names = list_corruptions()
            d = depth[0, 0].round().clamp(0, 255).to(torch.uint8).cpu().numpy()
            broken = corrupt(d, names[index % len(names)], 0.5, eval_rng(index))
            depth = torch.from_numpy(broken).float()[None, None].to(rgb.device)
            prompt = self._prompt(model, rgb_p, pad_to_multiple(depth))[0]
        else:
            prompt = self._prompt(model, rgb_p, None)[0]
        return self.segmenter(rgb_p, prompt=prompt)[..., :h, :w]

"""``geomprompt pretrain-encoder``: a warm start for the prompt module's ViT without downloads.

The paper starts GeomPrompt's ViT from ImageNet weights. Where none can be had (offline, the
demo), this pretrains one timm ViT on a dataset's training images, predicting their depth: the
patch tokens of the RGB go through a 1x1 convolution to one value per 16x16 patch, fitted (L1)
to the patch's mean depth ``/ 255``. Only the RGB and depth of the ``train`` split are read (no
labels, never the test split). The encoder's weights are written as a timm state dict
(safetensors), the file ``train --encoder-weights FILE`` starts from; the depth head is dropped.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from geomprompt.config import (
    data_field,
    device_field,
    option,
    out_field,
    seed_field,
    workers_field,
)

__all__ = ["WarmStartConfig", "pretrain_encoder"]

_f = option
_PATCH = 16


@dataclass
class WarmStartConfig:
    """``geomprompt pretrain-encoder``: one ViT pretrained on the training images' depth."""

    data: str | None = data_field()
    out: str | None = out_field("encoder weights file to write (.safetensors)")
    encoder: str = _f("vit_small_patch16_224", "timm /16 ViT (the prompt module's --encoder)")
    image_size: int = _f(480, "ViT img_size (the prompt module's --image-size)")
    epochs: int = _f(3, "passes over the training images")
    batch_size: int = _f(8, "images per optimizer step")
    crop: str = _f("480x480", "training crop HxW (a multiple of 16 each)")
    scales: list[float] = _f([0.75, 1.0, 1.25], "random-scale choices")
    flip: bool = _f(True, "random horizontal flip")
    lr: float = _f(5e-4, "AdamW learning rate (constant after a one-epoch linear warm-up)")
    weight_decay: float = _f(0.01, "AdamW weight decay")
    seed: int = seed_field("seed of initialisation, data order and augmentation")
    device: str = device_field()
    workers: int = workers_field()

    def check(self) -> None:
        from geomprompt import checks as c

        c.at_least(self, 1, "epochs", "batch_size")
        c.at_least(self, 16, "image_size")
        c.at_least(self, 0, "seed", "workers", "weight_decay")
        c.in_range(self, 0, 1, "lr", open_low=True)
        h, w = c.hw(self, "crop")
        if h % _PATCH or w % _PATCH:
            raise ValueError(f"--crop {self.crop}: expected H and W that are multiples of 16")
        c.positive(self, "scales")
        if self.out and Path(self.out).suffix != ".safetensors":
            raise ValueError(
                f"--out {self.out}: expected a .safetensors file name, e.g. encoder.safetensors"
            )


def _batches(cfg: WarmStartConfig, epoch: int) -> Any:
    """The training images of ``epoch``, augmented as the prompt training does (seeded by
    ``(seed, epoch, index)``), in an order drawn from ``(seed, epoch)``."""
    from torch.utils.data import DataLoader

    from geomprompt.data import RGBDDataset
    from geomprompt.training.tasks import TrainView, _train_transform

    base = RGBDDataset(cfg.data, "train")
    view = TrainView(base, _train_transform(cfg), cfg.seed, epoch)
    order = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
    return DataLoader(
        view, batch_size=cfg.batch_size, shuffle=True, generator=order, num_workers=cfg.workers
    )


def pretrain_encoder(cfg: WarmStartConfig, force: bool = False) -> dict[str, Any]:
    """Pretrain ``cfg.encoder`` on the depth of ``cfg.data``'s training images; write its
    weights to ``cfg.out`` (atomically; an existing file is replaced only with ``force``).

    Returns:
        ``{"out": file, "losses": mean L1 per epoch}``.
    """
    from safetensors.torch import save_file

    from geomprompt import runtime
    from geomprompt.config import check_config
    from geomprompt.models.geomprompt import _build_encoder
    from geomprompt.utils import atomic_write

    check_config(cfg)
    if Path(str(cfg.out)).exists() and not force:
        raise FileExistsError(
            f"--out {cfg.out} exists; add --force to replace it, or write another file"
        )
    device = runtime.resolve_device(cfg.device)
    runtime.seed_everything(cfg.seed)
    vit = _build_encoder(cfg.encoder, False, cfg.image_size, True, None).to(device)
    head = nn.Conv2d(int(vit.embed_dim), 1, 1).to(device)
    params = [*vit.parameters(), *head.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    losses: list[float] = []
    step, warmup = 0, None
    for epoch in range(cfg.epochs):
        total, n = 0.0, 0
        loader = _batches(cfg, epoch)
        warmup = warmup or max(1, len(loader))
        for batch in loader:
            rgb, depth = batch["rgb"].to(device), batch["depth"].to(device).float()
            b, _, h, w = rgb.shape
            tokens = vit.forward_features(rgb)[:, vit.num_prefix_tokens :, :]
            grid = tokens.reshape(b, h // _PATCH, w // _PATCH, -1).permute(0, 3, 1, 2)
            target = F.adaptive_avg_pool2d(depth / 255.0, grid.shape[-2:])
            loss = F.l1_loss(head(grid), target)
            for g in opt.param_groups:
                g["lr"] = cfg.lr * min(1.0, (step + 1) / warmup)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            step += 1
            total, n = total + float(loss.detach()) * b, n + b
        losses.append(total / max(n, 1))
        print(f"pretrain-encoder: epoch {epoch + 1}/{cfg.epochs}, depth L1 {losses[-1]:.4f}")
    state = {k: v.detach().cpu().contiguous() for k, v in vit.state_dict().items()}
    atomic_write(cfg.out, lambda tmp: save_file(state, str(tmp)))
    print(f"pretrain-encoder: wrote {cfg.out} (use it with train --encoder-weights)")
    return {"out": str(cfg.out), "losses": losses}

"""Test helpers: tiny RGB-D datasets in the SUN RGB-D layout, written by the tests."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image


def write_tiny_dataset(
    root: Path,
    n_train: int = 8,
    n_test: int = 4,
    size: tuple[int, int] = (64, 64),
    num_classes: int = 4,
    seed: int = 0,
) -> Path:
    """Scenes whose label is a function of depth bands and colour, so a model can learn them."""
    rng = np.random.default_rng(seed)
    h, w = size
    for sub in ("RGB", "Depth", "labels"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    names = []
    for i in range(n_train + n_test):
        yy, xx = np.mgrid[0:h, 0:w]
        depth = ((yy / h * 200 + rng.uniform(0, 55)) % 256).astype(np.uint8)
        label = (1 + (depth.astype(int) * num_classes) // 256).astype(np.uint8)
        label[:2] = 0  # an unlabelled strip
        rgb = rng.integers(0, 255, (h, w, 3), dtype=np.uint8) // 2 + (label[..., None] * 20)
        name = f"{i:04d}"
        Image.fromarray(rgb.astype(np.uint8)).save(root / "RGB" / f"{name}.jpg", quality=95)
        Image.fromarray(depth).save(root / "Depth" / f"{name}.png")
        Image.fromarray(label).save(root / "labels" / f"{name}.png")
        names.append(name)
    (root / "train.txt").write_text("".join(f"RGB/{n}.jpg\n" for n in names[:n_train]))
    (root / "test.txt").write_text("".join(f"RGB/{n}.jpg\n" for n in names[n_train:]))
    (root / "classes.txt").write_text("".join(f"class{k}\n" for k in range(num_classes)))
    return root


#: A prompt module small enough for export tests (ViT-Tiny at 64x64).
TINY_PROMPT = {"encoder": "vit_tiny_patch16_224", "image_size": 64, "residual_scale": 80.0}


def tiny_prompt(name: str = "geomprompt_vits16", seed: int = 3):
    """A tiny prompt module whose zero-initialised layers are drawn (seeded) instead: zeros
    would hide half of an exported graph."""
    import torch

    from geomprompt.models import create_model

    model = create_model(name, **TINY_PROMPT).eval()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            if not p.any():
                p.copy_(0.05 * torch.randn(p.shape, generator=gen))
    return model


def write_tiny_checkpoints(root: Path) -> Path:
    """``root/prompt`` (GeomPrompt), ``root/rec`` (Recovery), ``root/seg`` (DFormer-Tiny, 4
    classes): run folders as ``geomprompt train``/``train-segmenter`` write them."""
    from geomprompt.models import create_model
    from geomprompt.models.io import save_pretrained

    names = ["a", "b", "c", "d"]
    save_pretrained(
        tiny_prompt(),
        root / "prompt",
        method="geomprompt",
        segmenter="dformer_tiny",
        class_names=names,
    )
    save_pretrained(
        tiny_prompt("geomprompt_recovery_vits16"),
        root / "rec",
        method="recovery",
        segmenter="dformer_tiny",
        class_names=names,
    )
    save_pretrained(create_model("dformer_tiny", num_classes=4), root / "seg")
    return root

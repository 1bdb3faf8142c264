"""The paper's training recipe, step by step: ``fit`` against a plain-torch transcription.

The transcription below is the authors' loop (kja7/geomprompt train.py; docs/recipe.md) written out
with nothing from :mod:`geomprompt.training.loop`: AdamW with one group for ``encoder.*`` and one
for the rest, the learning-rate factor per optimizer step, gradient accumulation that averages,
``clip_grad_norm_``, ``ema.lerp_(w, rate)`` on the trainable parameters, the residual scale set
per epoch, and the loss ``seg + tv_weight * TV(raw) + l1_weight * mean|delta|``. It reuses the
project's model, frozen segmenter, data transform and loss terms; only the loop is transcribed.
"""

from __future__ import annotations

import copy
import dataclasses
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from torch.optim.optimizer import register_optimizer_step_pre_hook
from torch.utils.data import default_collate

from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.runtime import seed_everything
from geomprompt.training import loop
from geomprompt.training.config import PromptTrainConfig
from geomprompt.training.losses import delta_l1_loss, ohem_cross_entropy, tv_loss
from geomprompt.training.tasks import PromptTask
from helpers import write_tiny_dataset

LR_ENCODER, LR_DECODER = 3e-4, 1e-3
EPOCHS, BATCH, ACCUM, CLIP, EMA_RATE = 3, 2, 2, 0.5, 0.25


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    # 12 images, 2 carved out for validation: 10 to train on, global batch 4 -> two optimizer
    # steps per epoch and a tail of 2 images that does not fill a third.
    return write_tiny_dataset(tmp_path_factory.mktemp("data"), n_train=12, n_test=2)


@pytest.fixture(scope="module")
def seg_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    return save_pretrained(model, tmp_path_factory.mktemp("seg") / "ckpt")


def _cfg(data: Path, out: Path, seg_ckpt: Path) -> PromptTrainConfig:
    return PromptTrainConfig(
        data=str(data),
        out=str(out),
        segmenter="dformer_tiny",
        segmenter_checkpoint=str(seg_ckpt),
        encoder="vit_tiny_patch16_224",
        image_size=64,
        epochs=EPOCHS,
        batch_size=BATCH,
        effective_batch=BATCH * ACCUM,
        crop="64x64",
        scales=[0.75, 1.0],
        warmup_epochs=1,
        workers=0,
        val_fraction=1 / 6,
        lr_encoder=LR_ENCODER,
        lr_decoder=LR_DECODER,
        grad_clip=CLIP,
        ema_rate=EMA_RATE,
        tv_weight=1e-2,  # larger than the paper's, so that a lost term shows in a few steps
        l1_weight=5e-2,
        checkpoint_every=0,
        device="cpu",
    )


def _transcription(cfg: PromptTrainConfig) -> list[dict]:
    """The authors' loop on the same model and data; after every optimizer step: the model's and
    the EMA's state, the pre-clipping gradient norm and the two learning rates."""
    seed_everything(cfg.seed)  # the same initial weights as fit()
    task = PromptTask()
    train, _ = task.build(cfg, torch.device("cpu"), None)
    model, segmenter = task.module, task.segmenter
    model.train()
    trainable = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    encoder = [p for n, p in trainable if n.startswith("encoder.")]
    rest = [p for n, p in trainable if not n.startswith("encoder.")]
    assert encoder and rest
    optimizer = torch.optim.AdamW(
        [{"params": encoder, "lr": cfg.lr_encoder}, {"params": rest, "lr": cfg.lr_decoder}],
        weight_decay=cfg.weight_decay,
        fused=True,  # as fit() builds it: the default update, its arithmetic in another order
    )
    ema = copy.deepcopy(model).requires_grad_(False)
    # Deliberate difference: the project drops the tail of an epoch that does not fill an
    # optimizer step (here 10 % 4 = 2 images); the authors' loop would take one more step on
    # it, averaged over its length. So: steps_per_epoch = floor(n / global batch).
    steps_per_epoch = len(train) // (BATCH * ACCUM)
    total = cfg.epochs * steps_per_epoch
    warmup = round(cfg.warmup_epochs * steps_per_epoch)
    out, step = [], 0
    for epoch in range(cfg.epochs):
        s = cfg.scale_start + (cfg.scale_end - cfg.scale_start) * epoch / (cfg.epochs - 1)
        for m in (model, ema):
            m.set_residual_scale(s)
        view = task.train_view(train, epoch)  # augmentation seeded by (seed, epoch, index)
        # The data order is the project's (one permutation per epoch, seeded seed + epoch);
        # the authors shuffle with a DataLoader: any order, as long as both loops share it.
        order = torch.randperm(
            len(train), generator=torch.Generator().manual_seed(cfg.seed + epoch)
        )
        for i in range(steps_per_epoch):
            if step < warmup:
                factor = (step + 1) / warmup
            else:
                factor = (1 - (step - warmup) / (total - warmup)) ** cfg.poly_power
            optimizer.param_groups[0]["lr"] = cfg.lr_encoder * factor
            optimizer.param_groups[1]["lr"] = cfg.lr_decoder * factor
            for a in range(ACCUM):
                first = (i * ACCUM + a) * BATCH
                batch = default_collate([view[int(j)] for j in order[first : first + BATCH]])
                # Deliberate difference: fit() re-seeds the global RNG before every forward, from
                # (seed, step, micro-batch, rank), so that a resumed run draws what the
                # uninterrupted one drew (here: the fresh NMF bases of DFormer's LightHam head,
                # drawn on every forward); the authors' run draws from one running stream.
                torch.manual_seed((cfg.seed * 1_000_003 + step * ACCUM + a) % 2**63)
                prompt, delta, raw = model(batch["rgb"])
                logits = segmenter(batch["rgb"], prompt=prompt)
                loss = (
                    ohem_cross_entropy(logits, batch["label"], cfg.ohem_thresh, cfg.ohem_min_kept)
                    + cfg.tv_weight * tv_loss(raw)
                    + cfg.l1_weight * delta_l1_loss(delta)
                )
                (loss / ACCUM).backward()  # the mean over the effective batch
            norm = torch.nn.utils.clip_grad_norm_([p for _, p in trainable], cfg.grad_clip)
            optimizer.step()
            optimizer.zero_grad()
            with torch.no_grad():
                live = dict(model.named_parameters())
                for name, e in ema.named_parameters():
                    if live[name].requires_grad:
                        e.lerp_(live[name], cfg.ema_rate)
                # The authors' EMA holds the trainable weights and is evaluated with the live
                # model's buffers (BatchNorm statistics, s); the project's EMA module copies them.
                for e, b in zip(ema.buffers(), model.buffers()):
                    e.copy_(b)
            step += 1
            out.append(
                {
                    "model": {k: v.clone() for k, v in model.state_dict().items()},
                    "ema": {k: v.clone() for k, v in ema.state_dict().items()},
                    "norm": float(norm),
                    "lr": [g["lr"] for g in optimizer.param_groups],
                }
            )
    return out


def _fit_step_by_step(cfg: PromptTrainConfig, monkeypatch) -> tuple[PromptTask, list[dict]]:
    """``fit`` with a record, after every optimizer step, of what the transcription records,
    plus each AdamW group's learning rate, weight decay and parameters."""
    task, steps, pending = PromptTask(), [], {}
    real_clip, real_ema = torch.nn.utils.clip_grad_norm_, loop.ema_update

    def clip(params, max_norm, *args, **kwargs):
        norm = real_clip(params, max_norm, *args, **kwargs)
        pending["max_norm"], pending["norm"] = max_norm, float(norm)
        return norm

    def ema_update(ema, model, rate):
        real_ema(ema, model, rate)
        names = {id(p): n for n, p in task.module.named_parameters()}
        optimizer = pending.pop("optimizer")
        steps.append(
            {
                "model": {k: v.clone() for k, v in model.state_dict().items()},
                "ema": {k: v.clone() for k, v in ema.state_dict().items()},
                "groups": [
                    (g["lr"], g["weight_decay"], sorted(names[id(p)] for p in g["params"]))
                    for g in optimizer.param_groups
                ],
                **pending,
            }
        )
        pending.clear()

    def before_step(optimizer, args, kwargs):
        pending["optimizer"] = optimizer

    with monkeypatch.context() as patch:
        patch.setattr(torch.nn.utils, "clip_grad_norm_", clip)
        patch.setattr(loop, "ema_update", ema_update)
        handle = register_optimizer_step_pre_hook(before_step)
        try:
            loop.fit(task, cfg)
        finally:
            handle.remove()
    return task, steps


def test_fit_follows_the_authors_loop_step_by_step(data, seg_ckpt, tmp_path, monkeypatch):
    cfg = _cfg(data, tmp_path / "run", seg_ckpt)
    task, got = _fit_step_by_step(cfg, monkeypatch)
    want = _transcription(cfg)
    assert len(got) == len(want) == EPOCHS * 2
    encoder = sorted(n for n, p in task.module.named_parameters() if n.startswith("encoder."))
    rest = sorted(n for n, p in task.module.named_parameters() if not n.startswith("encoder."))
    for step, (g, w) in enumerate(zip(got, want), start=1):
        at = f"after optimizer step {step}"
        assert [names for _, _, names in g["groups"]] == [encoder, rest], (
            f"AdamW groups are not (encoder.*, the rest) {at}"
        )
        lrs = [lr for lr, _, _ in g["groups"]]
        assert lrs == pytest.approx(w["lr"], rel=1e-12), f"learning rates (encoder, rest) {at}"
        assert [wd for _, wd, _ in g["groups"]] == [cfg.weight_decay] * 2, f"weight decay {at}"
        assert g.get("max_norm") == CLIP, f"no clipping at {CLIP} {at}"
        assert g["norm"] == pytest.approx(w["norm"], rel=1e-6), f"gradient norm {at}"
        for part in ("model", "ema"):
            assert g[part].keys() == w[part].keys()
            for key, value in w[part].items():
                torch.testing.assert_close(
                    g[part][key],
                    value,
                    rtol=1e-6,
                    atol=1e-7,
                    msg=f"{part} {key} differs {at}",
                )
    clipped = sum(w["norm"] > CLIP for w in want)
    assert clipped >= 2, f"clipping triggered on {clipped} steps: the test lost its point"
    # The schedule the transcription followed: warm-up over epoch 1, then poly to 0.
    assert [w["lr"][1] / LR_DECODER for w in want] == pytest.approx(
        [0.5, 1.0, 1.0, 0.75**0.9, 0.5**0.9, 0.25**0.9]
    )
    # best/ holds the EMA at the end of the best epoch, not the raw weights.
    run = Path(cfg.out)
    meta = json.loads((run / "best" / "config.json").read_text())
    assert meta["weights"] == "ema"
    at_best = want[meta["epoch"] * 2 - 1]
    best = load_file(str(run / "best" / "model.safetensors"))
    assert best.keys() == at_best["ema"].keys()
    for key, value in at_best["ema"].items():
        torch.testing.assert_close(
            best[key], value, rtol=1e-6, atol=1e-7, msg=f"best/ {key} is not the EMA's"
        )
    raw = at_best["model"]
    assert any(not torch.allclose(best[k], raw[k], atol=1e-4) for k in raw)


def test_prompt_defaults_are_the_papers_recipe():
    """GeomPrompt paper, section 4.1, and the authors' code (kja7/geomprompt; docs/recipe.md)."""
    expected = {
        "epochs": 300,
        "effective_batch": 32,  # the authors: 2 per GPU on 8 GPUs, with accumulation
        "batch_size": 2,
        "lr_encoder": 3e-5,
        "lr_decoder": 1e-4,
        "weight_decay": 0.01,
        "warmup_epochs": 10,
        "poly_power": 0.9,
        "grad_clip": 1.0,
        "scale_start": 15.0,
        "scale_end": 80.0,
        "constant_scale": False,
        "ema": True,
        "ema_rate": 0.001,
        "loss": "ohem",
        "ohem_thresh": 0.6,
        "ohem_min_kept": 256,
        "tv_weight": 1e-5,
        "l1_weight": 5e-4,
        "crop": "480x480",  # SUN RGB-D (NYUv2: 480x640)
        "scales": [0.5, 0.75, 1.0, 1.25, 1.5, 1.75],
        "flip": True,
        "encoder": "vit_small_patch16_224",
        "image_size": 480,
        "use_adapter": True,
        "use_lowpass": True,
        "freeze_encoder": False,
        "p_clean": 0.2,
        "severity_min": 0.1,
        "severity_max": 0.9,
        "keep_weight": 0.0,  # the paper's loss: no keep term
        "method": "geomprompt",
        # Deliberate difference (docs/recipe.md): validation on a split carved from train; the
        # authors pick the best EMA checkpoint on test (--val-split test).
        "val_split": "auto",
    }
    defaults = {}
    for f in dataclasses.fields(PromptTrainConfig):
        if f.default is not dataclasses.MISSING:
            defaults[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            defaults[f.name] = f.default_factory()
    assert {k: defaults[k] for k in expected} == expected

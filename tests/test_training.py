"""The training loop: frozen segmenter, schedules, exact resume, DDP equivalence, configs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from geomprompt.config import (
    add_config_arguments,
    config_from_args,
    config_from_yaml_text,
    dump_yaml,
)
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.training.cli import train_prompt, train_segmenter
from geomprompt.training.config import PromptTrainConfig, SegmenterTrainConfig
from geomprompt.training.loop import TrainingError, fit
from geomprompt.training.schedule import lr_factor, residual_scale
from geomprompt.training.tasks import PromptTask
from helpers import write_tiny_dataset
from test_distributed import one_and_two_processes


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data"), n_train=10, n_test=2)


@pytest.fixture(scope="module")
def seg_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    return save_pretrained(model, tmp_path_factory.mktemp("seg") / "ckpt")


def _cfg(data, out, seg_ckpt, **kw) -> PromptTrainConfig:
    base = dict(
        data=str(data),
        out=str(out),
        segmenter="dformer_tiny",
        segmenter_checkpoint=str(seg_ckpt),
        encoder="vit_tiny_patch16_224",
        image_size=64,
        epochs=3,
        batch_size=2,
        effective_batch=4,
        crop="64x64",
        scales=[0.75, 1.0],
        warmup_epochs=1,
        workers=0,
        val_fraction=0.2,
        ema_rate=0.1,
        checkpoint_every=1,
        lr_encoder=1e-3,
        lr_decoder=1e-3,
    )
    base.update(kw)
    return PromptTrainConfig(**base)


def _seg_cfg(data, out, **kw) -> SegmenterTrainConfig:
    """One epoch of a tiny segmenter run on the test dataset."""
    base = dict(
        data=str(data),
        out=str(out),
        segmenter="dformer_tiny",
        epochs=1,
        batch_size=2,
        effective_batch=4,
        crop="64x64",
        scales=[1.0],
        warmup_epochs=0,
        workers=0,
        lr=1e-3,
    )
    base.update(kw)
    return SegmenterTrainConfig(**base)


def test_schedule_formulas():
    assert lr_factor(0, 10, 100) == pytest.approx(0.1)
    assert lr_factor(9, 10, 100) == pytest.approx(1.0)
    assert lr_factor(10, 10, 100) == pytest.approx(1.0)
    assert lr_factor(55, 10, 100) == pytest.approx(0.5**0.9)
    assert residual_scale(0, 300) == 15.0 and residual_scale(299, 300) == 80.0
    assert residual_scale(1, 3) == pytest.approx(47.5)


def test_training_changes_only_prompt_and_follows_schedules(data, seg_ckpt, tmp_path):
    cfg = _cfg(data, tmp_path / "run", seg_ckpt)
    seg_before = load_file(str(seg_ckpt / "model.safetensors"))
    task = PromptTask()
    summary = fit(task, cfg)
    after = task.segmenter.model.state_dict()
    for k, v in seg_before.items():
        assert torch.equal(after[k], v), f"segmenter entry {k} changed"
    # 8 train images / global batch 4 -> 2 steps per epoch, 3 epochs, 2 warm-up steps.
    hist = [h for h in summary["history"] if "loss" in h]
    assert [h["step"] for h in hist] == [1, 2, 3, 4, 5, 6]
    for h in hist:
        expected = lr_factor(h["step"] - 1, 2, 6) * 1e-3
        assert h["lr"] == pytest.approx([expected, expected])
        assert h["residual_scale"] == residual_scale((h["step"] - 1) // 2, 3)
    run = Path(cfg.out)
    assert (run / "config.yaml").is_file() and (run / "best" / "config.json").is_file()
    meta = json.loads((run / "best" / "config.json").read_text())
    assert meta["segmenter"] == "dformer_tiny" and meta["method"] == "geomprompt"
    from geomprompt.models.fingerprint import weights_fingerprint

    assert meta["segmenter_weights"] == weights_fingerprint(seg_ckpt)  # compared at load
    # The prompt module's weights moved.
    init = create_model("geomprompt_vits16", encoder="vit_tiny_patch16_224", image_size=64)
    trained = load_file(str(run / "last" / "model.safetensors"))
    assert not torch.equal(
        trained["decoder.conv1.weight"], init.state_dict()["decoder.conv1.weight"]
    )


def test_resume_mid_epoch_is_exact(data, seg_ckpt, tmp_path):
    full = _cfg(data, tmp_path / "full", seg_ckpt, method="recovery")
    fit(PromptTask(), full)
    part = _cfg(data, tmp_path / "part", seg_ckpt, method="recovery")
    with pytest.raises(TrainingError, match="stopped after 3"):
        fit(PromptTask(), part, stop_after_steps=3)  # mid-epoch 2
    fit(PromptTask(), part, resume=True)
    a = load_file(str(tmp_path / "full" / "last" / "model.safetensors"))
    b = load_file(str(tmp_path / "part" / "last" / "model.safetensors"))
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ea = load_file(str(tmp_path / "full" / "last" / "ema.safetensors"))
    eb = load_file(str(tmp_path / "part" / "last" / "ema.safetensors"))
    assert all(torch.equal(ea[k], eb[k]) for k in ea)


def _clean_correction(run: Path, data: Path) -> float:
    """Mean |raw - depth| (grey levels) of a trained Recovery on the clean training depth."""
    from geomprompt.data import EvalTransform, RGBDDataset
    from geomprompt.models.io import from_pretrained

    module = from_pretrained(run / "last").eval()
    ds = RGBDDataset(data, "train", transform=EvalTransform("single"))
    moved = []
    with torch.no_grad():
        for i in range(len(ds)):
            s = ds[i]
            rgb, d = s["rgb"][None], s["depth"][None]
            raw = module.forward_u8(rgb, d).raw
            moved.append((raw - d).abs().mean().item())
    return sum(moved) / len(moved)


def test_keep_weight_holds_recovery_to_clean_depth(data, seg_ckpt, tmp_path):
    kw = dict(method="recovery", p_clean=1.0, l1_weight=0.0, tv_weight=0.0, scale_start=80.0)
    free = _cfg(data, tmp_path / "free", seg_ckpt, **kw)
    held = _cfg(data, tmp_path / "held", seg_ckpt, keep_weight=100.0, **kw)
    fit(PromptTask(), free)
    summary = fit(PromptTask(), held)
    assert all("keep" in h for h in summary["history"] if "loss" in h)
    moved_free = _clean_correction(Path(free.out), data)
    moved_held = _clean_correction(Path(held.out), data)
    assert moved_free > 0.5, "the segmentation loss alone should move clean depth"
    assert moved_held < moved_free / 3, (moved_held, moved_free)
    with pytest.raises(ValueError, match="--method recovery"):
        _cfg(data, tmp_path / "x", seg_ckpt, keep_weight=1.0).check()


def test_recovery_items_say_whether_their_depth_was_left_clean():
    # the keep term counts the images left clean: an item is clean exactly when the sampler
    # left its depth as it was
    import numpy as np

    from geomprompt.corruptions import CorruptionSampler
    from geomprompt.data.transforms import TrainTransform
    from geomprompt.training.tasks import TrainView
    from test_modality_dropout import _Columns

    sampler = CorruptionSampler(p_clean=0.5, severity_range=(0.6, 0.9))
    view = TrainView(_Columns(16), TrainTransform(crop=(8, 12), scales=(1.0,)), seed=2, epoch=0,
                     corrupter=sampler)  # fmt: skip
    items = [view[i] for i in range(16)]
    clean = [bool(it["depth_clean"]) for it in items]
    assert 3 <= sum(clean) <= 13
    for it, c in zip(items, clean):
        same = np.array_equal(it["depth_broken"][0].numpy(), it["depth_u8"].numpy().astype(float))
        assert not c or same  # a clean item's depth is untouched
    assert any(not c and not np.array_equal(it["depth_broken"][0].numpy(),
                                            it["depth_u8"].numpy().astype(float))
               for it, c in zip(items, clean))  # fmt: skip


def test_existing_run_needs_resume_or_force(data, seg_ckpt, tmp_path):
    cfg = _cfg(data, tmp_path / "run", seg_ckpt, epochs=1)
    train_prompt(cfg)
    with pytest.raises(FileExistsError, match="--resume"):
        train_prompt(cfg)
    train_prompt(cfg, force=True)
    with pytest.raises(FileNotFoundError, match="no last"):
        train_prompt(_cfg(data, tmp_path / "fresh", seg_ckpt), resume=True)


def test_non_finite_loss_stops_with_step_and_batch(data, seg_ckpt, tmp_path, monkeypatch):
    task = PromptTask()
    real = task.loss
    calls = {"n": 0}

    def poisoned(net, batch, device, cfg):
        loss, logs = real(net, batch, device, cfg)
        calls["n"] += 1
        return (loss * float("nan") if calls["n"] == 3 else loss), logs

    monkeypatch.setattr(task, "loss", poisoned)
    with pytest.raises(TrainingError, match="non-finite loss at optimizer step 1") as err:
        fit(task, _cfg(data, tmp_path / "run", seg_ckpt))
    assert "images [" in str(err.value)
    assert (tmp_path / "run" / "last" / "model.safetensors").is_file()  # step 1 was kept


def test_training_runs_without_tensorboard(data, tmp_path, monkeypatch, capsys):
    """With ``tensorboard`` hidden from the import system a run trains the same weights, writes
    no ``tb/`` and says in one line how to get the logs."""
    from geomprompt.training.logs import NO_TENSORBOARD

    with_tb = train_segmenter(_seg_cfg(data, tmp_path / "tb"))
    assert (tmp_path / "tb" / "tb").is_dir()
    assert NO_TENSORBOARD not in capsys.readouterr().out
    with monkeypatch.context() as patch:
        patch.setitem(sys.modules, "tensorboard", None)
        patch.setitem(sys.modules, "torch.utils.tensorboard", None)
        without = train_segmenter(_seg_cfg(data, tmp_path / "none"))
    out = capsys.readouterr().out
    assert out.count(NO_TENSORBOARD) == 1 and 'pip install -e ".[train]"' in NO_TENSORBOARD
    assert not (tmp_path / "none" / "tb").exists()
    assert without["steps"] == with_tb["steps"] > 0
    a = load_file(str(tmp_path / "tb" / "last" / "model.safetensors"))
    b = load_file(str(tmp_path / "none" / "last" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_config_round_trip_and_flag_override(tmp_path):
    cfg = PromptTrainConfig(
        data="d", out="o", segmenter="dformer_tiny", segmenter_checkpoint="s", epochs=7,
        scales=[1.0, 1.5], flip=False,
    )  # fmt: skip
    again = config_from_yaml_text(dump_yaml(cfg), PromptTrainConfig)
    assert again == cfg
    path = tmp_path / "c.yaml"
    path.write_text(dump_yaml(cfg))
    p = argparse.ArgumentParser()
    add_config_arguments(p, PromptTrainConfig)
    args = p.parse_args(["--config", str(path), "--epochs", "9", "--method", "recovery"])
    got = config_from_args(args, PromptTrainConfig)
    assert got.epochs == 9 and got.method == "recovery" and got.flip is False
    path.write_text("epochz: 3\n")
    with pytest.raises(ValueError, match="unknown settings \\['epochz'\\]"):
        config_from_args(p.parse_args(["--config", str(path)]), PromptTrainConfig)


def test_yaml_config_values_get_the_field_types_or_a_clear_error(tmp_path):
    p = argparse.ArgumentParser()
    add_config_arguments(p, PromptTrainConfig)
    path = tmp_path / "c.yaml"
    # PyYAML reads 3e-5 (no dot) as the string "3e-5": it must still be the number.
    path.write_text(
        "data: d\nout: o\nsegmenter: dformer_tiny\nsegmenter_checkpoint: s\n"
        "lr_encoder: 3e-5\nepochs: 1e2\nscales: [1, 1.5]\n"
    )
    cfg = config_from_args(p.parse_args(["--config", str(path)]), PromptTrainConfig)
    assert cfg.lr_encoder == pytest.approx(3e-5) and isinstance(cfg.lr_encoder, float)
    assert cfg.epochs == 100 and isinstance(cfg.epochs, int)
    assert cfg.scales == [1.0, 1.5]
    for text, message in [
        ("lr_decoder: fast\n", "lr_decoder: expected a number"),
        ("epochs: 2.5\n", "epochs: expected a whole number"),
        ("flip: 'no'\n", "flip: expected true or false"),
        ("scales: 1.0\n", "scales: expected a list"),
        ("scales: [1.0, big]\n", "scales\\[1\\]: expected a number"),
    ]:
        path.write_text(text)
        with pytest.raises(ValueError, match=f"c.yaml: {message}"):
            config_from_args(p.parse_args(["--config", str(path)]), PromptTrainConfig)


def test_train_segmenter_then_prompt_from_run_folder(data, tmp_path):
    summary = train_segmenter(_seg_cfg(data, tmp_path / "seg", segmenter="geminifusion_mit_b0"))
    assert summary["steps"] == 2 and (tmp_path / "seg" / "best" / "model.safetensors").is_file()
    cfg = _cfg(data, tmp_path / "gp", tmp_path / "seg", segmenter="geminifusion_mit_b0", epochs=1)
    assert train_prompt(cfg)["steps"] == 2


def test_rgb_only_segmenter_never_sees_the_depth(data, tmp_path):
    import shutil

    import numpy as np
    from PIL import Image

    noisy = tmp_path / "noisy"
    shutil.copytree(data, noisy)
    rng = np.random.default_rng(1)
    for png in sorted((noisy / "Depth").glob("*.png")):
        shape = np.asarray(Image.open(png)).shape
        Image.fromarray(rng.integers(0, 256, shape, dtype=np.uint8)).save(png)

    def weights(root: Path, depth_input: str) -> dict[str, torch.Tensor]:
        out = tmp_path / f"{root.name}_{depth_input}"
        cfg = _seg_cfg(root, out, decoder_channels=32, depth_input=depth_input)
        train_segmenter(cfg)
        meta = json.loads((out / "best" / "config.json").read_text())
        assert meta["depth_input"] == depth_input
        return load_file(str(out / "last" / "model.safetensors"))

    def same(a, b) -> bool:
        return all(torch.equal(a[k], b[k]) for k in a)

    assert same(weights(data, "zeros"), weights(noisy, "zeros"))  # depth never reaches it
    assert not same(weights(data, "gt"), weights(noisy, "gt"))  # while an RGB-D one uses it


@pytest.mark.slow
@pytest.mark.skipif(not torch.distributed.is_available(), reason="no torch.distributed")
@pytest.mark.parametrize("method", ["geomprompt", "recovery"])
def test_torchrun_two_processes_match_one(data, seg_ckpt, tmp_path, method):
    common = [
        "--data", str(data), "--segmenter", "dformer_tiny", "--segmenter-checkpoint", str(seg_ckpt),
        "--encoder", "vit_tiny_patch16_224", "--image-size", "64", "--method", method,
        "--epochs", "2", "--batch-size", "2", "--effective-batch", "4", "--crop", "64x64",
        "--workers", "0", "--warmup-epochs", "1", "--val-fraction", "0.2",
        "--lr-encoder", "3e-4", "--lr-decoder", "1e-3", "--ema-rate", "0.1", "--device", "cpu",
        # A clip that triggers rescales every gradient to the same norm, which would hide a
        # wrong gradient scale (DDP or accumulation averaging) from the optimizer state too.
        "--grad-clip", "1000",
    ]  # fmt: skip
    # One process with accumulation 2 (in the background) against two with accumulation 1.
    port = 29517 + (method == "recovery")
    one_and_two_processes(["train", *common], tmp_path, port)
    h1 = json.loads((tmp_path / "one" / "summary.json").read_text())["history"]
    h2 = json.loads((tmp_path / "two" / "summary.json").read_text())["history"]
    l1 = [h["loss"] for h in h1 if "loss" in h]
    l2 = [h["loss"] for h in h2 if "loss" in h]
    assert len(l1) == len(l2) == 4
    assert l1 == pytest.approx(l2, rel=1e-4, abs=1e-5)
    assert h2[0]["residual_scale"] == h1[0]["residual_scale"]
    # Final weights, EMA and AdamW moments within 1e-6 (on CPU they are equal to the bit:
    # halving is exact, and each micro-batch draws the same seed in both layouts). AdamW's
    # update hardly depends on the gradient's scale, its moments do: a DDP that summed instead
    # of averaging (or an accumulation that did not average) shows in exp_avg. BatchNorm
    # running statistics are left out: one process updates them on both micro-batches of a
    # step, DDP keeps rank 0's (it broadcasts buffers from rank 0).
    bn_stats = ("running_mean", "running_var", "num_batches_tracked")
    for name in ("model.safetensors", "ema.safetensors"):
        a = load_file(str(tmp_path / "one" / "last" / name))
        b = load_file(str(tmp_path / "two" / "last" / name))
        assert a.keys() == b.keys()
        for key in (k for k in a if not k.endswith(bn_stats)):
            torch.testing.assert_close(b[key], a[key], rtol=1e-6, atol=1e-12, msg=f"{name} {key}")
    s1 = torch.load(tmp_path / "one" / "last" / "trainer_state.pt", weights_only=True)
    s2 = torch.load(tmp_path / "two" / "last" / "trainer_state.pt", weights_only=True)
    assert s1["optimizer"]["param_groups"] == s2["optimizer"]["param_groups"]
    for i, entry in s1["optimizer"]["state"].items():
        for key, value in entry.items():
            torch.testing.assert_close(
                s2["optimizer"]["state"][i][key], value, rtol=1e-6, atol=1e-12, msg=f"{i}.{key}"
            )


def test_prompt_task_starts_the_encoder_from_a_weights_file_and_input_scale(
    data, seg_ckpt, tmp_path
):
    import timm
    from safetensors.torch import save_file

    from geomprompt.training.tasks import PromptTask

    torch.manual_seed(3)
    vit = timm.create_model("vit_tiny_patch16_224", num_classes=0, global_pool="", img_size=128)
    weights = tmp_path / "vit.safetensors"
    save_file({k: v.contiguous() for k, v in vit.state_dict().items()}, str(weights))
    cfg = _cfg(data, tmp_path / "run", seg_ckpt, encoder_weights=str(weights), input_scale=2,
               image_size=128)  # fmt: skip
    task = PromptTask()
    task.build(cfg, torch.device("cpu"), None)
    got = task.module.encoder.state_dict()
    for key, value in vit.state_dict().items():
        torch.testing.assert_close(got[key], value, rtol=0, atol=0)
    assert task.module.input_scale == 2
    assert "pretrained_file" not in task.module.model_kwargs  # the source is not architecture

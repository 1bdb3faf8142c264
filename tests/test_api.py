"""The top-level API: light to import, every name resolves, and the calls behind it behave."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

import geomprompt as gp
from helpers import TINY_PROMPT, write_tiny_checkpoints, write_tiny_dataset


def test_import_is_light_and_every_name_resolves():
    code = (
        "import sys, geomprompt as gp; light = 'torch' not in sys.modules; "
        "[getattr(gp, n) for n in gp.__all__]; print(light, 'torch' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["True", "True"]  # torch only once a name is used
    assert set(gp.__all__) <= set(dir(gp))
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        gp.nope  # noqa: B018


def test_models_and_prompt_output():
    assert "dformer_tiny" in gp.list_models("dformer") and "geomprompt_vits16" in gp.list_models()
    model = gp.create_model("geomprompt_vits16", **TINY_PROMPT).eval()
    with torch.no_grad():
        out = model(torch.randn(1, 3, 64, 64))
    assert isinstance(out, gp.PromptOutput)
    prompt, delta, raw = out  # still a tuple
    assert prompt.shape == (1, 3, 64, 64) and delta.shape == (1, 1, 8, 8) and out.raw is raw


def test_load_segmenter_and_prompt_read_what_the_files_say(tmp_path):
    ckpt = write_tiny_checkpoints(tmp_path)
    seg = gp.load_segmenter(checkpoint=ckpt / "seg")  # the name comes from the checkpoint
    assert isinstance(seg, gp.FrozenSegmenter) and seg.num_classes == 4 and seg.frozen
    assert not any(p.requires_grad for p in seg.parameters())
    same = gp.load_segmenter("dformer_tiny", ckpt / "seg")
    assert all(
        torch.equal(a, b) for a, b in zip(seg.state_dict().values(), same.state_dict().values())
    )
    free = gp.load_segmenter("dformer_tiny", ckpt / "seg", freeze=False)  # train-segmenter's
    assert not free.frozen and all(p.requires_grad for p in free.parameters())
    rec = gp.load_prompt(ckpt / "rec")
    assert isinstance(rec, gp.PromptCheckpoint) and rec.method == "recovery"
    assert rec.segmenter == "dformer_tiny" and rec.flag == "--recovery-checkpoint"
    (tmp_path / "official.pth").write_bytes(b"")  # an official file records no model name
    with pytest.raises(ValueError, match="name the segmenter"):
        gp.load_segmenter(checkpoint=tmp_path / "official.pth")
    with pytest.raises(ValueError, match="not a GeomPrompt-Recovery"):
        gp.load_prompt(ckpt / "prompt", method="recovery")


def test_corrupt_takes_a_seed():
    depth = np.tile(np.arange(64, dtype=np.uint8), (48, 1))
    a = gp.corrupt(depth, "dropout", 0.5, seed=3)
    assert np.array_equal(a, gp.corrupt(depth, "dropout", 0.5, np.random.default_rng(3)))
    assert (a == 0).mean() > 0.1 and "dropout" in gp.list_corruptions()


def test_synth_and_training_calls_check_their_options_like_the_flags(tmp_path):
    out = gp.synth(tmp_path / "scenes", train=2, test=1, size="32x32")
    assert sorted(p.name for p in (out / "RGB").iterdir()) == [
        "test_000000.jpg",
        "train_000000.jpg",
        "train_000001.jpg",
    ]
    with pytest.raises(ValueError, match="--size 8x8"):
        gp.synth(tmp_path / "small", train=1, test=1, size="8x8")
    with pytest.raises(ValueError, match=r"epochz \(did you mean epochs\?\)"):
        gp.train_segmenter(out, "dformer_tiny", tmp_path / "run", epochz=3)
    with pytest.raises(ValueError, match="segmenter='dformer_base'"):
        gp.train_prompt(out, tmp_path / "official.pth", tmp_path / "gp")


def test_train_prompt_trains_the_method_asked(tmp_path):
    data = write_tiny_dataset(tmp_path / "data", n_train=4, n_test=1, size=(32, 32))
    ckpt = write_tiny_checkpoints(tmp_path / "ckpt")
    options = dict(encoder="vit_tiny_patch16_224", image_size=32, epochs=1, batch_size=2,
                   effective_batch=2, crop="32x32", scales=[1.0], warmup_epochs=0, workers=0,
                   val_fraction=0.25, device="cpu")  # fmt: skip
    gp.train_prompt(data, ckpt / "seg", tmp_path / "rec", method="recovery", **options)
    run = gp.load_prompt(tmp_path / "rec")
    assert run.method == "recovery" and run.flag == "--recovery-checkpoint"

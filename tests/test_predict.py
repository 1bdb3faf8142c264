"""``Pipeline`` and ``geomprompt predict`` on images, folders and a short video, and bad inputs."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from geomprompt.cli import main
from geomprompt.models import create_model
from geomprompt.models.io import CheckpointError, save_pretrained
from geomprompt.pipeline import Pipeline

TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64}
NAMES = ["wall", "floor", "chair", "table"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict_ckpt")
    meta = {"segmenter": "dformer_tiny", "class_names": NAMES}
    save_pretrained(
        create_model("geomprompt_vits16", **TINY), root / "prompt", task="prompt", **meta
    )
    save_pretrained(
        create_model("geomprompt_recovery_vits16", **TINY), root / "rec", task="recovery", **meta
    )
    save_pretrained(
        create_model("geomprompt_vits16", **TINY),
        root / "prompt_gf",
        task="prompt",
        segmenter="geminifusion_mit_b0",
        class_names=NAMES,
    )
    save_pretrained(create_model("dformer_tiny", num_classes=4), root / "seg")
    return root


@pytest.fixture(scope="module")
def pipe(ckpt):
    return Pipeline.from_checkpoints(
        segmenter="dformer_tiny",
        segmenter_checkpoint=ckpt / "seg",
        prompt_checkpoint=ckpt / "prompt",
        recovery_checkpoint=ckpt / "rec",
        device="cpu",
    )


def _rgb(h=64, w=64, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)


def _args(ckpt, *extra):
    return [
        "predict",
        "--segmenter",
        "dformer_tiny",
        "--segmenter-checkpoint",
        str(ckpt / "seg"),
        "--prompt-checkpoint",
        str(ckpt / "prompt"),
        *extra,
    ]


def test_pipeline_pads_and_crops_back(pipe):
    result = pipe(_rgb(50, 70))
    assert result.labels.shape == (50, 70) and result.prompt.shape == (50, 70)
    assert result.prompt.dtype == np.uint8 and result.depth_source == "geomprompt"
    assert result.logits.shape == (4, 50, 70)
    torch.testing.assert_close(result.probabilities.sum(0), torch.ones(50, 70))
    assert set(np.unique(result.labels)) <= set(range(4)) and result.class_names == NAMES
    # the per-call NMF bases are seeded: the same image gives the same logits
    torch.testing.assert_close(pipe(_rgb(50, 70)).logits, result.logits)


def test_pipeline_depth_routes(pipe):
    rgb, depth = _rgb(), np.random.default_rng(1).integers(0, 255, (64, 64), dtype=np.uint8)
    assert pipe(rgb, depth).depth_source == "recovery"
    pipe.trust_depth = True
    try:
        trusted = pipe(rgb, depth)
    finally:
        pipe.trust_depth = False
    assert trusted.depth_source == "depth"
    # fed as is: the prompt image is the depth itself
    assert np.abs(trusted.prompt.astype(int) - depth.astype(int)).max() <= 1


def test_pipeline_bad_inputs(pipe, ckpt):
    with pytest.raises(ValueError, match="too small"):
        pipe(_rgb(20, 64))
    with pytest.raises(ValueError, match="uint8"):
        pipe(_rgb().astype(np.float32))
    with pytest.warns(UserWarning, match="resized"):
        result = pipe(_rgb(), np.zeros((32, 32), np.uint8))
    assert result.warnings and result.labels.shape == (64, 64)
    pipe.strict = True
    try:
        with pytest.raises(ValueError, match="--strict"):
            pipe(_rgb(), np.zeros((32, 32), np.uint8))
    finally:
        pipe.strict = False
    no_rec = Pipeline.from_checkpoints(
        "dformer_tiny", ckpt / "seg", prompt_checkpoint=ckpt / "prompt", device="cpu"
    )
    with pytest.raises(ValueError, match="--trust-depth"):
        no_rec(_rgb(), np.zeros((64, 64), np.uint8))


def test_checkpoint_for_another_segmenter_is_refused(ckpt):
    with pytest.raises(CheckpointError, match="trained for the segmenter geminifusion_mit_b0"):
        Pipeline.from_checkpoints(
            "dformer_tiny", ckpt / "seg", prompt_checkpoint=ckpt / "prompt_gf"
        )
    with pytest.raises(CheckpointError, match="--recovery-checkpoint"):
        Pipeline.from_checkpoints("dformer_tiny", ckpt / "seg", prompt_checkpoint=ckpt / "rec")


def test_predict_folder_writes_all_files(ckpt, tmp_path, capsys):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(2):
        Image.fromarray(_rgb(64, 96, seed=i)).save(folder / f"im{i}.jpg")
    out = tmp_path / "out"
    assert main(_args(ckpt, str(folder), "--out", str(out))) == 0, capsys.readouterr().err
    for i in range(2):
        for suffix in ("_labels.png", "_overlay.png", "_prompt.png", ".json"):
            assert (out / "imgs" / f"im{i}{suffix}").is_file()
        labels = np.array(Image.open(out / "imgs" / f"im{i}_labels.png"))
        assert labels.shape == (64, 96) and labels.min() >= 1 and labels.max() <= 4
        overlay = np.array(Image.open(out / "imgs" / f"im{i}_overlay.png"))
        assert overlay.shape[0] == 64 and overlay.shape[1] > 96  # legend panel
        summary = json.loads((out / "imgs" / f"im{i}.json").read_text())
        assert summary["depth_source"] == "geomprompt" and summary["class_names"] == NAMES
        assert abs(sum(summary["class_pixel_fractions"].values()) - 1) < 1e-4
    assert len(json.loads((out / "predictions.json").read_text())["outputs"]) == 2


def test_predict_video(ckpt, tmp_path, capsys):
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 64))
    assert writer.isOpened()
    for i in range(3):
        writer.write(_rgb(seed=10 + i))
    writer.release()
    out = tmp_path / "out"
    assert main(_args(ckpt, str(video), "--out", str(out))) == 0, capsys.readouterr().err
    summary = json.loads((out / "clip.json").read_text())
    assert [f["frame"] for f in summary["frames"]] == [0, 1, 2]
    for i in range(3):
        for suffix in ("_labels.png", "_overlay.png", "_prompt.png"):
            assert (out / "clip" / f"frame_{i:06d}{suffix}").is_file()


def test_predict_image_with_depth_and_strict(ckpt, tmp_path, capsys):
    img, depth = tmp_path / "a.png", tmp_path / "a_depth.png"
    Image.fromarray(_rgb()).save(img)
    Image.fromarray(np.full((48, 48), 100, np.uint8)).save(depth)
    base = _args(ckpt, str(img), "--recovery-checkpoint", str(ckpt / "rec"), "--depth", str(depth))
    assert main([*base, "--out", str(tmp_path / "o1")]) == 0
    summary = json.loads((tmp_path / "o1" / "a.json").read_text())
    assert summary["depth_source"] == "recovery" and "resized" in summary["warnings"][0]
    assert main([*base, "--out", str(tmp_path / "o2"), "--strict"]) == 2
    assert "--strict" in capsys.readouterr().err


def test_predict_unreadable_inputs(ckpt, tmp_path, capsys):
    bad_img, bad_vid = tmp_path / "bad.jpg", tmp_path / "bad.mp4"
    bad_img.write_bytes(b"not an image")
    bad_vid.write_bytes(b"not a video")
    assert main(_args(ckpt, str(bad_img), "--out", str(tmp_path / "o"))) == 2
    assert "cannot read image" in capsys.readouterr().err
    assert main(_args(ckpt, str(bad_vid), "--out", str(tmp_path / "o"))) == 2
    assert "cannot read video" in capsys.readouterr().err
    assert main(_args(ckpt, str(tmp_path / "missing.png"), "--out", str(tmp_path / "o"))) == 2
    assert "does not exist" in capsys.readouterr().err

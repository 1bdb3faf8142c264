"""``Pipeline`` and ``geomprompt predict`` on images, folders and a short video, bad inputs, the
one prompt-checkpoint loader, and predict seeing the depth evaluation sees."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import yaml
from PIL import Image

from geomprompt.cli import main
from geomprompt.models import create_model
from geomprompt.models.io import CheckpointError, load_prompt, save_pretrained
from geomprompt.predict import Pipeline

TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64}
NAMES = ["wall", "floor", "chair", "table"]


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    root = tmp_path_factory.mktemp("predict_ckpt")
    meta = {"segmenter": "dformer_tiny", "class_names": NAMES}
    # "method" is what `geomprompt train` writes; without it the model name says the method
    save_pretrained(
        create_model("geomprompt_vits16", **TINY), root / "prompt", method="geomprompt", **meta
    )
    save_pretrained(
        create_model("geomprompt_recovery_vits16", **TINY), root / "rec", method="recovery", **meta
    )
    save_pretrained(create_model("geomprompt_vits16", **TINY), root / "prompt_bare", **meta)
    save_pretrained(
        create_model("geomprompt_vits16", **TINY),
        root / "prompt_gf",
        method="geomprompt",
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
    with pytest.raises(CheckpointError, match="trained for the frozen segmenter geminifusion_mit"):
        Pipeline.from_checkpoints(
            "dformer_tiny", ckpt / "seg", prompt_checkpoint=ckpt / "prompt_gf"
        )
    with pytest.raises(
        CheckpointError,
        match="is a GeomPrompt-Recovery checkpoint.*pass it as --recovery-checkpoint",
    ):
        Pipeline.from_checkpoints("dformer_tiny", ckpt / "seg", prompt_checkpoint=ckpt / "rec")
    with pytest.raises(CheckpointError, match="GeomPrompt checkpoint.*--prompt-checkpoint"):
        Pipeline.from_checkpoints("dformer_tiny", ckpt / "seg", recovery_checkpoint=ckpt / "prompt")


def test_one_loader_reads_the_method_or_the_model_name(ckpt):
    new = load_prompt(ckpt / "prompt", "geomprompt", "dformer_tiny")
    old = load_prompt(ckpt / "prompt_bare", segmenter="dformer_tiny")  # no method recorded
    rec = load_prompt(ckpt / "rec")  # any method
    assert (new.method, old.method, rec.method) == ("geomprompt", "geomprompt", "recovery")
    assert new.segmenter == "dformer_tiny" and new.flag == "--prompt-checkpoint"
    assert rec.flag == "--recovery-checkpoint" and rec.module.is_recovery
    assert not new.module.training and new.config["class_names"] == NAMES
    assert set(new.info) == {"prompt_checkpoint", "prompt_variant", "prompt_options"}
    assert new.info["prompt_variant"] == "full"
    built = load_prompt(rec.module, "recovery")  # a module passes through
    assert built.module is rec.module and built.info["prompt_checkpoint"] is None
    with pytest.raises(CheckpointError, match="pass it as --recovery-checkpoint"):
        load_prompt(rec.module, "geomprompt")
    with pytest.raises(CheckpointError, match="--segmenter-checkpoint"):
        load_prompt(ckpt / "seg")  # a segmenter's weights
    with pytest.raises(CheckpointError, match="--recovery-checkpoint .*missing does not exist"):
        load_prompt(ckpt / "missing", "recovery")


def test_pipeline_seeds_dformer_as_evaluation_does(pipe):
    """``seed`` s draws DFormer's NMF bases after torch.manual_seed(eval_seed(s))."""
    from geomprompt.data.transforms import normalize_rgb
    from geomprompt.runtime import eval_seed

    rgb = _rgb(64, 96)
    x = normalize_rgb(rgb)[None]
    with torch.no_grad():
        prompt = pipe.prompt(x)[0]
        torch.manual_seed(eval_seed(0))
        ref = pipe.segmenter(x, prompt=prompt)[0]
    torch.testing.assert_close(pipe(rgb).logits, ref)


def test_pipeline_precision(ckpt):
    with pytest.raises(ValueError, match="needs a CUDA device"):
        Pipeline.from_checkpoints(
            "dformer_tiny", ckpt / "seg", ckpt / "prompt", device="cpu", precision="fp16"
        )
    bf16 = Pipeline.from_checkpoints(
        "dformer_tiny", ckpt / "seg", ckpt / "prompt", device="cpu", precision="bf16"
    )
    result = bf16(_rgb())
    assert bf16.info["precision"] == "bf16" and result.logits.dtype == torch.float32
    assert result.labels.shape == (64, 64)


def test_predict_reads_16_bit_depth_as_millimetres_the_dataset_by_its_rule(ckpt, tmp_path, capsys):
    """A 16-bit depth PNG: the dataset (and so evaluation) keeps its rule, ``d/256`` truncated;
    predict reads the file as millimetres and feeds the segmenter its min-max 8-bit encoding
    (near = 0, holes 0), exactly the map of :func:`encode_depth`; ``--depth-scale`` changes
    only the unit, not the min-max map."""
    from geomprompt.data import RGBDDataset
    from geomprompt.depth_encoding import encode_depth, metric_depth
    from geomprompt.predict.io import read_depth

    root = tmp_path / "data"
    for sub in ("RGB", "Depth", "labels"):
        (root / sub).mkdir(parents=True)
    # d/256 with fractions above .5 (461/256 = 1.8 -> 1, not 2), and values past 255*256
    d16 = np.random.default_rng(3).integers(0, 65535, (64, 96), dtype=np.uint16)
    d16[0, :4] = [461, 511, 65535, 0]
    Image.fromarray(_rgb(64, 96)).save(root / "RGB" / "x.png")
    assert cv2.imwrite(str(root / "Depth" / "x.png"), d16)
    Image.fromarray(np.ones((64, 96), np.uint8)).save(root / "labels" / "x.png")
    (root / "test.txt").write_text("RGB/x.png\n")
    eval_depth = RGBDDataset(root, "test", classes=NAMES)[0]["depth_u8"]
    assert eval_depth[0, :4].tolist() == [1, 1, 255, 0]
    want = encode_depth(metric_depth(d16))
    lo, hi = d16[d16 > 0].min(), d16.max()
    assert want[0, :4].tolist() == [round((461 - lo) / (hi - lo) * 255),
                                   round((511 - lo) / (hi - lo) * 255), 255, 0]  # fmt: skip
    np.testing.assert_array_equal(read_depth(root / "Depth" / "x.png"), want)
    np.testing.assert_array_equal(read_depth(root / "Depth" / "x.png", depth_scale=0.01), want)
    # a room at 0.5-5 m in millimetres spans the 8-bit range instead of 2-19 of it
    room = np.linspace(500, 5000, 64 * 96).reshape(64, 96).astype(np.uint16)
    assert cv2.imwrite(str(tmp_path / "room.png"), room)
    u8 = read_depth(tmp_path / "room.png")
    assert u8.min() == 0 and u8.max() == 255
    # end to end: with --trust-depth the prompt image is the depth the segmenter was fed
    args = _args(ckpt, str(root / "RGB" / "x.png"), "--depth", str(root / "Depth" / "x.png"))
    assert main([*args, "--trust-depth", "--out", str(tmp_path / "o")]) == 0
    fed = np.array(Image.open(tmp_path / "o" / "x_prompt.png"))
    np.testing.assert_array_equal(fed, want)
    # routed: the millimetres are read the same way before the router and the sensor route
    assert main([*args, "--route", "sensor", "--out", str(tmp_path / "r")]) == 0
    np.testing.assert_array_equal(np.array(Image.open(tmp_path / "r" / "x_prompt.png")), want)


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
    cfg = yaml.safe_load((out / "config.yaml").read_text())  # the resolved config
    assert cfg["inputs"] == [str(folder)] and cfg["segmenter"] == "dformer_tiny"
    assert (cfg["device"], cfg["precision"], cfg["seed"]) == ("auto", "auto", 0)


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


def test_each_video_starts_its_own_routing_hysteresis(ckpt, tmp_path, capsys):
    # video a has no depth (all zeros: GeomPrompt at once), video b good depth; b's routes are
    # the same after a as alone (a switch to the sensor route waits 3 frames within a video)
    ramp = np.tile(np.linspace(40, 220, 64), (64, 1)).astype(np.uint8)
    for name, depth in (("a", np.zeros((64, 64), np.uint8)), ("b", ramp)):
        writer = cv2.VideoWriter(str(tmp_path / f"{name}.avi"), cv2.VideoWriter_fourcc(*"MJPG"),
                                 5, (64, 64))  # fmt: skip
        (tmp_path / f"{name}_depth").mkdir()
        for i in range(3):
            writer.write(_rgb(seed=20 + i))
            Image.fromarray(depth).save(tmp_path / f"{name}_depth" / f"{i:03d}.png")
        writer.release()
    flags = ["--recovery-checkpoint", str(ckpt / "rec"), "--route", "auto"]

    def routes(out, *names):
        depth = ",".join(str(tmp_path / f"{n}_depth") for n in names)
        videos = [str(tmp_path / f"{n}.avi") for n in names]
        assert main(_args(ckpt, *videos, "--depth", depth, *flags, "--out", str(out))) == 0
        return {n: [f["route"] for f in json.loads((out / f"{n}.json").read_text())["frames"]]
                for n in names}  # fmt: skip

    both, alone = routes(tmp_path / "ab", "a", "b"), routes(tmp_path / "b_only", "b")
    assert both["a"] == ["geomprompt"] * 3 and alone["b"][0] == "sensor", (both, alone)
    assert both["b"] == alone["b"]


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


def _two_images_with_depth(ckpt, tmp_path):
    imgs, depths = [], []
    for i in range(2):
        img, d = tmp_path / f"im{i}.png", tmp_path / f"d{i}.png"
        Image.fromarray(_rgb(seed=i)).save(img)
        Image.fromarray(np.full((64, 64), 50 * i, np.uint8)).save(d)
        imgs.append(str(img))
        depths.append(str(d))
    return _args(ckpt, *imgs, "--trust-depth", "--out", str(tmp_path / "o")), depths


def test_predict_depth_list_is_one_comma_separated_token(ckpt, tmp_path, capsys):
    base, depths = _two_images_with_depth(ckpt, tmp_path)
    assert main([*base, "--depth", ",".join(depths)]) == 0  # one comma-separated list
    assert "deprecated" not in capsys.readouterr().err
    summary = json.loads((tmp_path / "o" / "im1.json").read_text())
    assert summary["depth_source"] == "depth" and summary["depth"] == depths[1]


def test_predict_depth_list_space_separated_is_refused(ckpt, tmp_path):
    base, depths = _two_images_with_depth(ckpt, tmp_path)
    with pytest.raises(SystemExit) as exc:
        main([*base, "--depth", *depths])  # lists are one comma-separated token
    assert exc.value.code == 2
    assert not (tmp_path / "o" / "im1.json").exists()


def test_decode_depth_is_the_dataset_s_rule():
    from geomprompt.data.dataset import DatasetError, decode_depth

    d16 = np.array([[0, 255, 256, 461], [511, 512, 65280, 65535]], np.uint16)
    np.testing.assert_array_equal(decode_depth(d16), [[0, 0, 1, 1], [1, 2, 255, 255]])
    grey = np.random.default_rng(0).integers(0, 255, (4, 5), dtype=np.uint8)
    np.testing.assert_array_equal(decode_depth(grey), grey)
    rgba = np.dstack([grey, grey, grey, np.full_like(grey, 255)])
    np.testing.assert_array_equal(decode_depth(rgba), grey)
    np.testing.assert_array_equal(decode_depth(np.float32([[1.9, -3.0, 300.0]])), [[1, 0, 255]])
    with pytest.raises(DatasetError, match="channels differ"):
        decode_depth(np.dstack([grey, grey + 1, grey]))
    with pytest.raises(DatasetError, match="NaN"):
        decode_depth(np.float32([[np.nan]]))

"""Datasets in the SUN RGB-D / NYUv2 layout, their errors, and the joint transforms."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from geomprompt.constants import IMAGENET_MEAN, IMAGENET_STD
from geomprompt.data import (
    NYUV2_CLASSES,
    SUNRGBD_CLASSES,
    DatasetError,
    EvalTransform,
    RGBDDataset,
    TrainTransform,
    collate,
    geminifusion_size,
)

H, W = 12, 16


def _scene(rng: np.random.Generator, k: int = 5):
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.integers(0, 256, (H, W), dtype=np.uint8)
    label = rng.integers(0, k + 1, (H, W), dtype=np.uint8)
    return rgb, depth, label


def _write_depth(path: Path, depth: np.ndarray, mode: str) -> np.ndarray:
    """Write ``depth`` in one of the accepted encodings; return the uint8 depth expected back."""
    if mode == "L":
        Image.fromarray(depth).save(path)
        return depth
    if mode in ("RGB", "RGBA"):
        chans = [depth] * 3 + ([np.full_like(depth, 255)] if mode == "RGBA" else [])
        Image.fromarray(np.stack(chans, -1), mode=mode).save(path)
        return depth
    if mode == "I16":
        d16 = depth.astype(np.uint16) * 257 + 3
        cv2.imwrite(str(path), d16)
        return np.clip(d16 / 256, 0, 255).astype(np.uint8)
    raise AssertionError(mode)


def make_dataset(
    root: Path,
    n: int = 3,
    depth_mode: str = "L",
    label_dir: str = "labels",
    list_format: str = "dformer",
    classes: list[str] | None = None,
    seed: int = 0,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    for sub in ("RGB", "Depth", label_dir):
        (root / sub).mkdir(parents=True, exist_ok=True)
    expected, lines = [], []
    for i in range(n):
        rgb, depth, label = _scene(rng)
        name = f"img{i}"
        Image.fromarray(rgb).save(root / "RGB" / f"{name}.png")  # lossless, for exact checks
        (root / "RGB" / f"{name}.png").rename(root / "RGB" / f"{name}.jpg")
        d = _write_depth(root / "Depth" / f"{name}.png", depth, depth_mode)
        Image.fromarray(label).save(root / label_dir / f"{name}.png")
        expected.append((rgb, d, label))
        if list_format == "dformer":
            lines.append(f"RGB/{name}.jpg")
        else:
            lines.append(f"RGB/{name}.jpg\t{label_dir}/{name}.png\tDepth/{name}.png")
    (root / "train.txt").write_text("\n".join(lines) + "\n")
    (root / "test.txt").write_text(lines[0] + "\n")
    if classes is not None:
        (root / "classes.txt").write_text("\n".join(classes) + "\n")
    return expected


def test_class_name_lists():
    assert len(SUNRGBD_CLASSES) == 37 and len(NYUV2_CLASSES) == 40
    assert SUNRGBD_CLASSES[:3] == ("wall", "floor", "cabinet") and SUNRGBD_CLASSES[-1] == "bag"
    assert NYUV2_CLASSES[-3:] == ("otherstructure", "otherfurniture", "otherprop")


@pytest.mark.parametrize("mode", ["L", "RGB", "RGBA", "I16"])
def test_depth_encodings_and_label_mapping(tmp_path, mode):
    expected = make_dataset(tmp_path, depth_mode=mode)
    ds = RGBDDataset(tmp_path, "train")
    assert len(ds) == 3 and ds.num_classes == 37
    for i, (rgb, depth, label) in enumerate(expected):
        s = ds[i]
        np.testing.assert_array_equal(s["rgb"], rgb)
        np.testing.assert_array_equal(s["depth_u8"], depth)
        assert s["depth_u8"].dtype == np.uint8 and s["label"].dtype == np.int64
        want = np.where(label == 0, 255, label.astype(np.int64) - 1)
        np.testing.assert_array_equal(s["label"], want)
        assert s["index"] == i and s["name"] == f"img{i}"


def test_geminifusion_list_format_matches_dformer(tmp_path):
    a = make_dataset(tmp_path / "a", list_format="dformer")
    make_dataset(tmp_path / "b", list_format="geminifusion")
    ds = RGBDDataset(tmp_path / "b", "train")
    for i, (rgb, depth, label) in enumerate(a):
        np.testing.assert_array_equal(ds[i]["rgb"], rgb)
        np.testing.assert_array_equal(ds[i]["depth_u8"], depth)
        np.testing.assert_array_equal(ds[i]["label"], np.where(label == 0, 255, label - 1.0))
    # rgb, label, depth order: swapping label and depth columns must change what is read
    lines = (tmp_path / "b" / "train.txt").read_text().splitlines()
    swapped = ["\t".join([p[0], p[2], p[1]]) for p in (ln.split("\t") for ln in lines)]
    (tmp_path / "b" / "swapped.txt").write_text("\n".join(swapped))
    with pytest.raises(DatasetError, match="holds value"):
        RGBDDataset(tmp_path / "b", tmp_path / "b" / "swapped.txt", classes=["x"] * 5)[0]


def test_class_rules(tmp_path):
    make_dataset(tmp_path / "sun")
    assert RGBDDataset(tmp_path / "sun").classes == SUNRGBD_CLASSES
    make_dataset(tmp_path / "nyu", label_dir="Label")
    assert RGBDDataset(tmp_path / "nyu").classes == NYUV2_CLASSES
    names = [f"c{i}" for i in range(6)]
    make_dataset(tmp_path / "own", classes=names)
    assert RGBDDataset(tmp_path / "own").classes == tuple(names)
    assert RGBDDataset(tmp_path / "sun", classes=names).num_classes == 6


def test_foreign_sun_folder_loads_with_only_its_path(tmp_path):
    """A SUN-RGB-D-layout folder written by another program (cv2, JPEG RGB, 8-bit depth)."""
    rng = np.random.default_rng(3)
    for sub in ("RGB", "Depth", "labels"):
        (tmp_path / sub).mkdir()
    for split, names in (("train", ["0001", "0002"]), ("test", ["0003"])):
        for name in names:
            cv2.imwrite(str(tmp_path / "RGB" / f"{name}.jpg"), rng.integers(0, 256, (30, 40, 3)))
            depth = np.tile(np.linspace(0, 255, 40).astype(np.uint8), (30, 1))
            cv2.imwrite(str(tmp_path / "Depth" / f"{name}.png"), depth)
            cv2.imwrite(str(tmp_path / "labels" / f"{name}.png"), rng.integers(0, 38, (30, 40)))
        (tmp_path / f"{split}.txt").write_text("".join(f"RGB/{n}.jpg\n" for n in names))
    ds = RGBDDataset(tmp_path)
    s = ds[1]
    assert len(ds) == 2 and s["rgb"].shape == (30, 40, 3) and s["depth_u8"][0, 0] == 0
    assert s["label"].max() <= 255 and len(RGBDDataset(str(tmp_path), "test")) == 1


def test_errors_name_the_file(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        RGBDDataset(tmp_path / "nowhere")
    make_dataset(tmp_path)
    with pytest.raises(DatasetError, match="val.txt"):
        RGBDDataset(tmp_path, "val")
    (tmp_path / "empty.txt").write_text("\n\n")
    with pytest.raises(DatasetError, match="lists no images"):
        RGBDDataset(tmp_path, "empty.txt")
    (tmp_path / "bad.txt").write_text("RGB/img0.jpg labels/img0.png\n")
    with pytest.raises(DatasetError, match=r"bad.txt:1"):
        RGBDDataset(tmp_path, "bad.txt")
    (tmp_path / "Depth" / "img1.png").unlink()
    with pytest.raises(DatasetError, match=r"Depth/img1.png"):
        RGBDDataset(tmp_path, "train")


def test_errors_on_bad_files(tmp_path):
    make_dataset(tmp_path, classes=["a", "b", "c"])  # labels go up to 5
    ds = RGBDDataset(tmp_path)
    with pytest.raises(DatasetError, match=r"img0.png holds value [45].*3 classes"):
        ds[0]
    make_dataset(tmp_path / "u")
    (tmp_path / "u" / "RGB" / "img2.jpg").write_bytes(b"not an image")
    with pytest.raises(DatasetError, match=r"cannot read RGB image .*img2.jpg"):
        RGBDDataset(tmp_path / "u")[2]
    Image.fromarray(np.zeros((H + 1, W), np.uint8)).save(tmp_path / "u" / "Depth" / "img1.png")
    with pytest.raises(DatasetError, match=r"sizes of sample 'img1' disagree.*Depth/img1.png"):
        RGBDDataset(tmp_path / "u")[1]
    colour = np.random.default_rng(0).integers(0, 256, (H, W, 3), dtype=np.uint8)
    Image.fromarray(colour).save(tmp_path / "u" / "Depth" / "img0.png")
    with pytest.raises(DatasetError, match="channels differ"):
        RGBDDataset(tmp_path / "u")[0]


def test_depth_fn_hook(tmp_path):
    expected = make_dataset(tmp_path)
    ds = RGBDDataset(tmp_path, depth_fn=lambda d, i: (255 - d).astype(np.uint8))
    np.testing.assert_array_equal(ds[1]["depth_u8"], 255 - expected[1][1])


def _aligned_sample(index: int = 0) -> dict:
    # label, depth and RGB encode the same per-column pattern, so misalignment shows
    cols = np.tile(np.arange(W, dtype=np.uint8), (H, 1))
    label = (cols % 5).astype(np.int64)
    rgb = np.stack([cols * 10, cols * 10, np.full_like(cols, 7)], -1)
    return {"rgb": rgb, "depth_u8": cols * 10, "label": label, "index": index, "name": "x"}


def _unnormalize(rgb: torch.Tensor) -> torch.Tensor:
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (rgb * std + mean) * 255


def test_train_transform_alignment_and_padding():
    t = TrainTransform(crop=(H + 4, W - 6), scales=(1.0,), seed=1)
    seen_flip = set()
    for index in range(8):
        out = t(_aligned_sample(index))
        assert out["rgb"].shape == (3, H + 4, W - 6) and out["rgb"].dtype == torch.float32
        assert out["depth"].shape == (1, H + 4, W - 6) and out["label"].dtype == torch.int64
        assert out["depth_u8"].dtype == torch.uint8
        # rows 0-1 and the last two are padding (crop taller than the image, centred)
        assert (out["label"][:2] == 255).all() and (out["label"][-2:] == 255).all()
        assert (out["rgb"][:, :2] == 0).all() and (out["depth"][:, :2] == 0).all()
        valid = out["label"][2:-2]
        cols = out["depth"][0, 2:-2] / 10
        assert torch.equal(valid, cols.long() % 5)
        assert torch.allclose(_unnormalize(out["rgb"])[0, 2:-2], cols * 10, atol=1e-3)
        seen_flip.add(bool(cols[0, 0] > cols[0, -1]))
    assert seen_flip == {True, False}


def test_train_transform_reproducible_per_seed_epoch_index():
    sample = {**_aligned_sample(5), "rgb": np.random.default_rng(0).integers(0, 256, (H, W, 3))}
    sample["rgb"] = sample["rgb"].astype(np.uint8)
    t = TrainTransform(crop=(8, 8), seed=3)
    a, b = t(dict(sample)), t(dict(sample))
    assert torch.equal(a["rgb"], b["rgb"]) and torch.equal(a["label"], b["label"])
    outs = []
    for epoch in range(6):
        t.set_epoch(epoch)
        outs.append(t(dict(sample))["rgb"])
    assert any(not torch.equal(outs[0], o) for o in outs[1:])
    t2 = TrainTransform(crop=(8, 8), seed=3)
    t2.set_epoch(4)
    assert torch.equal(t2(dict(sample))["rgb"], outs[4])


def test_train_transform_scales_use_nearest_for_depth_and_label():
    t = TrainTransform(crop=(2 * H, 2 * W), scales=(1.5,), flip=False)
    out = t(_aligned_sample())
    assert set(out["depth_u8"].unique().tolist()) <= {10 * c for c in range(W)}
    assert set(out["label"].unique().tolist()) <= {0, 1, 2, 3, 4, 255}
    assert (out["label"] != 255).sum() == round(1.5 * H) * round(1.5 * W)


def test_eval_transforms():
    assert geminifusion_size(530, 730) == ((480, 661), (480, 672))
    s = _aligned_sample()
    for protocol in ("dformer", "authors", "single"):
        out = EvalTransform(protocol)(dict(s))
        assert out["rgb"].shape == (3, H, W) and torch.equal(
            out["label"], torch.from_numpy(s["label"])
        )
    out = EvalTransform("geminifusion", short_side=20, multiple=8)(dict(s))
    (h1, w1), (h2, w2) = geminifusion_size(H, W, 20, 8)
    assert (h1, w1) == (20, 27) and (h2, w2) == (24, 32)
    assert out["rgb"].shape == (3, 24, 32) and out["depth"].shape == (1, 24, 32)
    assert out["label"].shape == (24, 32) and set(out["label"].unique().tolist()) <= set(range(5))
    with pytest.raises(ValueError, match="protocol"):
        EvalTransform("nope")


def test_loader_with_collate(tmp_path):
    make_dataset(tmp_path, n=4)
    ds = RGBDDataset(tmp_path, transform=TrainTransform(crop=(8, 8)))
    loader = torch.utils.data.DataLoader(ds, batch_size=2, collate_fn=collate)
    batch = next(iter(loader))
    assert batch["rgb"].shape == (2, 3, 8, 8) and batch["label"].shape == (2, 8, 8)
    assert batch["index"].tolist() == [0, 1] and batch["name"] == ["img0", "img1"]
    with pytest.raises(ValueError, match="differ in size"):
        collate([EvalTransform()(_aligned_sample()), ds[0]])

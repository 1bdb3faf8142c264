"""The procedural RGB-D scene generator: geometry, determinism, layout, ranges, coverage."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from geomprompt.data import RGBDDataset, TrainTransform
from geomprompt.data.synth import SYNTH_CLASSES, depth_to_uint8, generate_dataset, render_item
from geomprompt.data.synth import materials as mt
from geomprompt.data.synth.layout import sample_scene
from geomprompt.data.synth.raycast import raycast
from geomprompt.data.synth.render import render
from geomprompt.data.synth.scene import LABEL, Camera, SceneBuilder

SIZE = (48, 64)


def _camera(pos, h=31, w=41, f=30.0) -> Camera:
    """Looking along +z, no tilt; odd sizes put the centre ray through a pixel centre."""
    return Camera(
        np.array(pos, float), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
        np.array([0, 0, 1.0]), f, f, w / 2, h / 2, h, w,
    )  # fmt: skip


def _lights() -> dict:
    return {
        "light_pos": np.array([2.0, 2.5, 2.0]), "light_color": np.ones(3, np.float32),
        "light_power": 1.0, "fill_dir": np.array([0, 1.0, 0], np.float32),
        "fill_power": 0.2, "ambient": 0.2,
    }  # fmt: skip


def _builder() -> SceneBuilder:
    b = SceneBuilder(np.array([4.0, 3.0, 5.0]))
    b.add_material(mt.paint(np.random.default_rng(0)))
    return b


def test_raycast_matches_analytic_depths():
    b = _builder()
    obj = b.new_object()
    b.box([2.0, 1.5, 3.0], [0.5, 0.5, 0.25], 0.0, LABEL["cabinet"], 0, obj)
    b.cylinder([1.5, 2.0], 0.2, 0.0, 3.0, LABEL["lamp"], 0, b.new_object())
    cam = _camera([2.0, 1.5, 0.5])
    hits = raycast(b.build(cam, np.zeros(6, int), _lights()))
    depth = hits.depth.reshape(cam.height, cam.width)
    label = b.build(cam, np.zeros(6, int), _lights()).surf_label[hits.surf].reshape(depth.shape)
    # centre ray hits the box front face at z = 2.75, i.e. 2.25 m in front of the camera
    assert depth[15, 20] == pytest.approx(2.25, abs=1e-4) and label[15, 20] == LABEL["cabinet"]
    # the box spans |x| <= 0.5 at 2.25 m: f * 0.5 / 2.25 = 6.7 pixels either side of centre
    assert label[15, 20 + 6] == LABEL["cabinet"] and label[15, 20 + 8] == LABEL["wall"]
    assert depth[15, 20 + 8] == pytest.approx(4.5, abs=1e-4)  # back wall at z = 5
    np.testing.assert_allclose(hits.normal.reshape(31, 41, 3)[15, 20], [0, 0, -1])
    # column 10 looks straight at the cylinder's axis (0.5 m left, 1.5 m ahead); the hit is
    # r = 0.2 short of the axis along the ray, so its camera depth is (|axis| - r) * cos
    axis = np.hypot(0.5, 1.5)
    assert label[15, 10] == LABEL["lamp"]
    assert depth[15, 10] == pytest.approx((axis - 0.2) * 1.5 / axis, abs=1e-3)
    # floor below the horizon: depth of a floor pixel = camera height / slope of the ray
    v = (30 + 0.5 - 15.5) / 30
    assert label[30, 35] == LABEL["floor"] and depth[30, 35] == pytest.approx(1.5 / v, rel=1e-4)


def test_rotated_box_and_occlusion():
    b = _builder()
    b.box([2.0, 1.5, 3.0], [0.5, 0.5, 0.5], np.pi / 4, LABEL["bed"], 0, b.new_object())
    b.box([2.0, 1.5, 1.5], [0.1, 0.1, 0.1], 0.0, LABEL["chair"], 0, b.new_object())
    cam = _camera([2.0, 1.5, 0.5])
    scene = b.build(cam, np.zeros(6, int), _lights())
    hits = raycast(scene)
    depth = hits.depth.reshape(31, 41)
    label = scene.surf_label[hits.surf].reshape(31, 41)
    assert label[15, 20] == LABEL["chair"] and depth[15, 20] == pytest.approx(0.9, abs=1e-4)
    # a cube turned 45 degrees is a diamond |x'| + |z'| <= 0.5 sqrt(2) around (2, 3); the ray
    # of column 24 (x' = 4/30 t, z' = t - 2.5) meets its face x' - z' = 0.5 sqrt(2)
    assert label[15, 24] == LABEL["bed"]
    t = (2.5 - 0.5 * np.sqrt(2)) / (1 - 4 / 30)
    assert depth[15, 24] == pytest.approx(t, abs=1e-3)


def test_render_item_is_deterministic_and_varies():
    a, b = render_item(0, "train", 3, SIZE, True), render_item(0, "train", 3, SIZE, True)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.holes, b.holes)  # the sensor's holes are fixed by the seed
    np.testing.assert_array_equal(a.label, b.label)
    others = [render_item(0, "train", 4, SIZE, True), render_item(0, "test", 3, SIZE, True)]
    others.append(render_item(1, "train", 3, SIZE, True))
    for o in others:
        assert not np.array_equal(a.rgb, o.rgb)
        assert not np.array_equal(a.holes, o.holes)


def test_frame_value_ranges():
    f = render_item(0, "train", 0, SIZE)
    assert f.rgb.shape == (*SIZE, 3) and f.rgb.dtype == np.uint8 and f.rgb.std() > 5
    assert f.depth.dtype == np.float32 and 0.05 < f.depth.min() < f.depth.max() < 12
    assert f.label.dtype == np.uint8 and f.label.max() <= len(SYNTH_CLASSES)
    d8 = depth_to_uint8(f.depth)
    assert d8.min() == 0 and d8.max() == 255
    near = np.unravel_index(np.argmin(f.depth), SIZE)
    assert d8[near] == 0  # near = black, as in SUN RGB-D


def test_every_class_appears_in_a_small_set():
    counts = np.zeros(len(SYNTH_CLASSES) + 1, int)
    for i in range(24):
        counts += np.bincount(render_item(0, "train", i, SIZE).label.ravel(), minlength=13) > 0
    missing = [c for c, n in zip(SYNTH_CLASSES, counts[1:]) if n == 0]
    assert not missing, f"classes never rendered in 24 images: {missing}"
    assert counts[1] == 24  # a wall is always in view


def test_classes_share_materials_and_differ_by_geometry():
    """Cabinets in the wall's own texture and tables in the floor's exist (depth is needed)."""

    def same(a, b) -> bool:  # the same texture field (jittered copies keep kind and offset)
        return a.kind == b.kind and np.array_equal(a.offset, b.offset)

    wall_cab = floor_table = 0
    for i in range(40):
        s = sample_scene(np.random.default_rng(i), *SIZE)
        wall = s.materials[s.room_material[2]]
        floor = s.materials[s.room_material[0]]
        for surf, lab in enumerate(s.surf_label[6:], 6):
            m = s.materials[s.surf_material[surf]]
            wall_cab += lab == LABEL["cabinet"] and same(m, wall)
            floor_table += lab == LABEL["table"] and same(m, floor)
    assert wall_cab > 0 and floor_table > 0


def test_generate_dataset_layout_and_loader(tmp_path):
    out = generate_dataset(tmp_path / "ds", n_train=5, n_test=2, size=SIZE, seed=7,
                           sensor_holes=True)  # fmt: skip
    assert out == tmp_path / "ds"
    train = (out / "train.txt").read_text().splitlines()
    test = (out / "test.txt").read_text().splitlines()
    assert train == [f"RGB/train_{i:06d}.jpg" for i in range(5)] and len(test) == 2
    assert (out / "classes.txt").read_text().splitlines() == list(SYNTH_CLASSES)
    name = "train_000002"
    rgb = Image.open(out / "RGB" / f"{name}.jpg")
    depth = np.array(Image.open(out / "Depth" / f"{name}.png"))
    label = np.array(Image.open(out / "labels" / f"{name}.png"))
    assert rgb.format == "JPEG" and rgb.size == (SIZE[1], SIZE[0])
    assert depth.dtype == np.uint8 and depth.min() == 0 and depth.max() == 255
    frame = render_item(7, "train", 2, SIZE, holes=True)
    np.testing.assert_array_equal(label, frame.label)
    np.testing.assert_array_equal(depth, depth_to_uint8(frame.sensor_depth))
    assert frame.holes.any() and (depth[frame.holes] == 0).all()  # the sensor's holes are 0
    ds = RGBDDataset(out, "train", transform=TrainTransform(crop=SIZE))
    assert ds.classes == SYNTH_CLASSES and len(ds) == 5
    s = ds[2]
    assert s["rgb"].shape == (3, *SIZE) and s["label"].dtype == torch.int64
    assert int(s["label"][s["label"] != 255].max()) < len(SYNTH_CLASSES)
    assert len(RGBDDataset(out, "test")) == 2


def test_clean_frames_carry_sensor_like_holes():
    # sabotage: `holes = (depth < NEAR_LIMIT) | (depth > far)` as `np.zeros(hw, bool)` in
    # sensor_holes left the clean frames hole-free (the share test fails); dropping the edge term
    # left no hole beside the depth edges
    from geomprompt.data.synth import sensor
    from geomprompt.data.synth.sensor import NEAR_LIMIT, sensor_holes

    frames = [render_item(0, "train", i, SIZE, holes=True) for i in range(12)]
    assert render_item(0, "train", 0, SIZE).holes is None  # off by default: perfect depth
    shares = np.array([f.holes.mean() for f in frames])
    assert 0.04 < shares.mean() < 0.3 and (shares > 0).all()  # real clean depth: 7-19%
    for f in frames:  # holes come in blobs and runs, not as isolated pixels (dropout's mark)
        h = f.holes
        inner = h[1:-1, 1:-1]
        neighbours = h[:-2, 1:-1] | h[2:, 1:-1] | h[1:-1, :-2] | h[1:-1, 2:]
        assert (inner & ~neighbours).sum() <= 0.1 * max(1, inner.sum())
    # each cause on a hand-made frame: range limits, and the far side of a depth edge
    rng = np.random.default_rng(0)
    scene = sample_scene(np.random.default_rng(1), *SIZE)
    depth = np.full(SIZE, 2.0, np.float32)
    depth[:, : SIZE[1] // 2] = 1.0  # a near object on the left
    depth[:4] = 0.2  # nearer than the sensor sees
    depth[-4:] = 20.0  # beyond any far limit
    holes = sensor_holes(depth, np.zeros(SIZE, np.int64), scene, rng)
    assert holes[:4].all() and holes[-4:].all() and NEAR_LIMIT > 0.2
    edge = sensor._far_side_of_edges(depth, 1)
    assert edge[10:-10, SIZE[1] // 2].all() and not edge[10:-10, SIZE[1] // 2 - 1].any()
    assert holes[10:-10, SIZE[1] // 2 : SIZE[1] // 2 + 1].any()


def test_generate_dataset_is_identical_across_runs_and_workers(tmp_path):
    a = generate_dataset(tmp_path / "a", 3, 1, size=(32, 40), seed=1)
    b = generate_dataset(tmp_path / "b", 3, 1, size=(32, 40), seed=1, workers=2)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) == 3 * 4 + 3
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


def test_generate_dataset_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="at least one image"):
        generate_dataset(tmp_path, 0, 0)
    with pytest.raises(ValueError, match="16x16"):
        generate_dataset(tmp_path, 1, 0, size=(8, 8))
    with pytest.raises(ValueError, match="workers"):
        generate_dataset(tmp_path, 1, 0, workers=0)


def test_render_uses_scene_camera_size():
    s = sample_scene(np.random.default_rng(5), 20, 30)
    f = render(s, np.random.default_rng(0))
    assert f.rgb.shape == (20, 30, 3) and f.label.shape == (20, 30)

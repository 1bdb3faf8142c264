"""DFormerv2 (geometry-prior encoder + LightHamHead): official parity, key manifests, shapes,
gradients, the official loader, the wrapper's input convention and the CLI."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from geomprompt.constants import IMAGENET_MEAN, IMAGENET_STD
from geomprompt.evaluation.protocols import default_protocol
from geomprompt.models import create_model, model_family
from geomprompt.models import dformerv2 as v2
from geomprompt.models.geometry_attention import GeoPriorGen, apply_rotary, rotate_pairs
from geomprompt.models.io import CheckpointError
from geomprompt.models.official import (
    OFFICIAL_CHECKPOINTS,
    load_official_checkpoint,
    load_segmenter_model,
    official_filename,
)
from geomprompt.models.registry import _MODELS
from geomprompt.models.segmenter import FrozenSegmenter
from helpers import write_tiny_dataset

PARITY = Path(__file__).parent / "fixtures" / "parity"
VARIANTS = ("small", "base", "large")
BUILDERS = {v: getattr(v2, f"dformerv2_{v}") for v in VARIANTS}
#: Official parameter counts in millions (S and B with 37 classes, L with 40) and key counts.
OFFICIAL_PARAMS_M = {"small": (37, 26.97), "base": (37, 54.20), "large": (40, 95.55)}
OFFICIAL_KEYS = {"small": 802, "base": 1268, "large": 1268}
TOL = 1e-4


def _case(variant: str) -> tuple[dict, dict[str, torch.Tensor]]:
    name = f"dformerv2_{variant}_sunrgbd"
    meta = json.loads((PARITY / f"{name}.json").read_text())
    return meta, load_file(str(PARITY / f"{name}.safetensors"))


def _fill_module():
    spec = importlib.util.spec_from_file_location("fill_reference", PARITY / "fill_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _filled(variant: str, meta: dict) -> v2.DFormerv2:
    """The case's model: every entry from ``fill_tensor`` except the module's own buffers."""
    fill, keep = _fill_module(), set(meta["constant_buffers"])
    model = BUILDERS[variant](num_classes=meta["num_classes"]).eval()
    state = model.state_dict()
    model.load_state_dict(
        {k: v if k in keep else fill.fill_tensor(k, v.shape, v.dtype) for k, v in state.items()}
    )
    return model


def _rel(ours: torch.Tensor, ref: torch.Tensor) -> float:
    assert ours.shape == ref.shape
    return ((ours.float() - ref.float()).abs().max() / ref.abs().max()).item()


def _manifest(model: torch.nn.Module) -> dict[str, list[int]]:
    return {k: list(v.shape) for k, v in model.state_dict().items()}


# --------------------------------------------------------------------------- parity
@pytest.mark.parametrize("variant", ["small", "base"])
def test_official_parity(variant: str) -> None:
    meta, data = _case(variant)
    assert meta["arch"] == f"dformerv2_{variant}" and meta["rgb_channel_order"] == "RGB"
    model = _filled(variant, meta)
    rgb, depth = data["rgb"], data["depth"]
    assert list(rgb.shape[-2:]) == meta["input_hw"]
    with torch.no_grad():
        torch.manual_seed(meta["decoder_rng_seed"])
        logits = model(rgb, depth)
        features = model.forward_features(rgb, depth)
        torch.manual_seed(meta["decoder_rng_seed"])
        one_channel = model(rgb, depth[:, :1])
    assert _rel(logits, data["logits"]) <= TOL
    for i, feat in enumerate(features):
        assert _rel(feat, data[f"feature{i}"]) <= TOL, f"feature{i}"
    assert _rel(one_channel, data["logits"]) <= TOL  # (B,1,H,W) depth: channel 0 is all it reads


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_official_parity_cuda() -> None:
    meta, data = _case("small")
    model = _filled("small", meta).cuda()
    with torch.no_grad():
        torch.manual_seed(meta["decoder_rng_seed"])  # the bases are drawn on the CPU, then moved
        logits = model(data["rgb"].cuda(), data["depth"].cuda())
    assert _rel(logits.cpu(), data["logits"]) <= TOL


def test_parity_depends_on_the_decoder_seed_and_the_depth() -> None:
    """Negative controls: the check above sees the NMF bases and the geometry prior."""
    meta, data = _case("small")
    model = _filled("small", meta)
    with torch.no_grad():
        torch.manual_seed(meta["decoder_rng_seed"] + 1)
        other_seed = model(data["rgb"], data["depth"])
        torch.manual_seed(meta["decoder_rng_seed"])
        other_depth = model(data["rgb"], data["depth"].roll(1, dims=1))  # channel 0 changes
    assert _rel(other_seed, data["logits"]) > 10 * TOL
    assert _rel(other_depth, data["logits"]) > 10 * TOL


@pytest.mark.parametrize("variant", ["small", "base"])
def test_state_dict_equals_official_keys(variant: str) -> None:
    meta, _ = _case(variant)
    model = BUILDERS[variant](num_classes=meta["num_classes"])
    ours = _manifest(model)
    assert list(ours) == list(meta["keys"])  # same names, in the same order
    assert ours == meta["keys"]
    buffers = {k for k, _ in model.named_buffers() if ".Geo." in k}
    assert buffers == set(meta["constant_buffers"])
    assert sum(p.numel() for p in model.parameters()) == meta["param_count"]["total"]


@pytest.mark.parametrize("variant", VARIANTS)
def test_parameter_and_key_counts(variant: str) -> None:
    num_classes, millions = OFFICIAL_PARAMS_M[variant]
    with torch.device("meta"):
        model = BUILDERS[variant](num_classes=num_classes)
    assert len(model.state_dict()) == OFFICIAL_KEYS[variant]
    n_params = sum(p.numel() for p in model.parameters())
    assert round(n_params / 1e6, 2) == millions, n_params
    assert model.family == "dformerv2" and model.num_classes == num_classes
    scales = [k for k in model.state_dict() if k.endswith("gamma_1")]
    assert (not scales) == (variant == "small")  # layer scale on stages 3-4 of B and L
    assert all(k.startswith(("backbone.layers.2.", "backbone.layers.3.")) for k in scales)


# --------------------------------------------------------------------------- parts
def test_geometry_prior_buffers_and_rotary() -> None:
    geo = GeoPriorGen(64, 4, initial_value=2, heads_range=4)
    assert geo.angle.shape == (16,) and geo.decay.shape == (4,)
    assert torch.equal(geo.angle[0::2], geo.angle[1::2])  # each frequency on a channel pair
    assert geo.angle[0] == 1.0 and geo.angle[-1] == pytest.approx(1e-4)
    torch.testing.assert_close(geo.decay[0], torch.log(torch.tensor(0.75)))
    assert (geo.decay < 0).all() and (geo.decay.diff() > 0).all()  # later heads reach further
    x = torch.arange(6.0).view(1, 1, 1, 1, 6)
    assert rotate_pairs(x).flatten().tolist() == [-1.0, 0.0, -3.0, 2.0, -5.0, 4.0]
    sin, cos = geo.rotary(3, 5)
    assert sin.shape == (3, 5, 16)
    q = torch.randn(2, 4, 3, 5, 16)
    torch.testing.assert_close(apply_rotary(q, sin, cos).norm(dim=-1), q.norm(dim=-1))


def test_geometry_prior_masks() -> None:
    geo = GeoPriorGen(32, 2, heads_range=4)
    with torch.no_grad():
        geo.weight.copy_(torch.tensor([0.5, 2.0]).view(2, 1, 1, 1))
    depth = torch.randn(2, 1, 20, 28)
    split = geo((4, 7), depth, decomposed=True)
    mask_h, mask_w = split.masks
    assert mask_h.shape == (2, 2, 7, 4, 4) and mask_w.shape == (2, 2, 4, 7, 7)
    full = geo((4, 7), depth, decomposed=False)
    (mask,) = full.masks
    assert mask.shape == (2, 2, 28, 28)
    grid = torch.nn.functional.interpolate(depth, (4, 7), mode="bilinear", align_corners=False)
    flat = grid.flatten(1)  # token t = i * 7 + j
    p, q = 3, 7 + 5  # tokens (0, 3) and (1, 5)
    expected = geo.decay * (0.5 * (1 + 2) + 2.0 * (flat[:, p] - flat[:, q]).abs()[:, None])
    torch.testing.assert_close(mask[:, :, p, q], expected)
    # Along a row the decomposed mask is the full mask restricted to that row.
    torch.testing.assert_close(mask_w[:, :, 1], mask[:, :, 7:14, 7:14])


# --------------------------------------------------------------------------- behaviour
def test_eval_draws_only_the_nmf_bases() -> None:
    model = v2.dformerv2_small(decoder_channels=64).eval()
    rgb, depth = torch.randn(2, 3, 64, 96), torch.randn(2, 1, 64, 96)
    with torch.no_grad():
        torch.manual_seed(7)
        first = model(rgb, depth)
        after_model = torch.rand(4)
        torch.manual_seed(7)
        second = model(rgb, depth)
    torch.manual_seed(7)
    torch.rand((2 * 1, 64, 64))  # (B*S, D, R): the one draw of the official forward
    assert torch.equal(first, second) and torch.equal(after_model, torch.rand(4))


def test_head_settings_and_norms() -> None:
    model = v2.dformerv2_base()
    head = model.decode_head
    assert head.conv_seg.in_channels == 1024 and head.squeeze.conv.out_channels == 512
    assert [m.eps for m in head.modules() if isinstance(m, torch.nn.BatchNorm2d)] == [1e-3] * 3
    bns = [m for m in model.backbone.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert len(bns) == 7 and all(m.eps == 1e-5 for m in bns)  # stem 4, patch merging 3
    lns = [m for m in model.backbone.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert sorted({m.eps for m in lns}) == [1e-6, 1e-5]
    assert all(m.eps == 1e-5 for m in model.backbone.extra_norms)


def test_dataset_picks_channel_order_and_decoder_width() -> None:
    with torch.device("meta"):
        sun = v2.dformerv2_small()
        nyu = v2.dformerv2_small(num_classes=40)
        nyu_large = v2.dformerv2_large(num_classes=40)
        explicit = v2.dformerv2_base(num_classes=40, dataset="sunrgbd")
    assert (sun.dataset, sun.rgb_order, sun.decode_head.conv_seg.in_channels) == (
        "sunrgbd",
        "RGB",
        1024,
    )
    assert (nyu.dataset, nyu.rgb_order, nyu.decode_head.conv_seg.in_channels) == (
        "nyuv2",
        "BGR",
        512,
    )
    assert nyu_large.decode_head.conv_seg.in_channels == 1024
    assert explicit.rgb_order == "RGB" and explicit.decode_head.conv_seg.in_channels == 1024
    with pytest.raises(ValueError, match="dataset must be one of"):
        v2.dformerv2_small(dataset="cityscapes")


def test_shapes_checked_and_one_channel_depth() -> None:
    model = v2.dformerv2_small(decoder_channels=64).eval()
    rgb = torch.randn(1, 3, 64, 64)
    with pytest.raises(ValueError, match="depth must be"):
        model(rgb, torch.randn(1, 3, 32, 64))
    with pytest.raises(ValueError, match="depth must be"):
        model(rgb, torch.randn(1, 2, 64, 64))
    with pytest.raises(ValueError, match="rgb must be"):
        model(torch.randn(1, 4, 64, 64), torch.randn(1, 1, 64, 64))


@pytest.mark.parametrize("variant", VARIANTS)
def test_forward_backward_every_parameter_gets_a_gradient(variant: str) -> None:
    torch.manual_seed(0)
    model = BUILDERS[variant](drop_path_rate=0.0, decoder_channels=64).train()
    rgb, depth = torch.randn(2, 3, 64, 64), torch.randn(2, 3, 64, 64)
    logits = model(rgb, depth)
    assert logits.shape == (2, 37, 64, 64)
    logits.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def _run_at(variant: str, hw: tuple[int, int]) -> None:
    model = BUILDERS[variant]().eval()
    rgb, depth = torch.randn(1, 3, *hw), torch.randn(1, 1, *hw)
    with torch.no_grad():
        feats = model.forward_features(rgb, depth)
        logits = model.decode_head(feats[1:])
    h, w = hw
    for i, (feat, c) in enumerate(zip(feats, v2.DFORMERV2_CONFIGS[variant]["dims"], strict=True)):
        for _ in range(2 if i == 0 else 1):
            h, w = (h + 1) // 2, (w + 1) // 2
        assert feat.shape == (1, c, h, w)
    assert torch.isfinite(logits).all() and logits.shape[-2:] == feats[1].shape[-2:]


@pytest.mark.parametrize("hw", [(480, 640), (427, 561)])
def test_small_runs_at_full_and_odd_sizes(hw: tuple[int, int]) -> None:
    _run_at("small", hw)


@pytest.mark.parametrize("variant", ["base", "large"])
def test_base_and_large_run_at_an_odd_size(variant: str) -> None:
    _run_at(variant, (161, 227))


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["base", "large"])
def test_base_and_large_run_at_a_full_scale_odd_size(variant: str) -> None:
    """427x561: the dataset's scale with odd sizes at every stage (214x281 ... 14x18); 480x640
    itself runs the same code on the small variant above (the variants differ in widths and
    depths only)."""
    _run_at(variant, (427, 561))


def test_logits_at_input_size() -> None:
    model = v2.dformerv2_small(decoder_channels=64).eval()
    with torch.no_grad():
        logits = model(torch.randn(1, 3, 65, 97), torch.randn(1, 3, 65, 97))
    assert logits.shape == (1, 37, 65, 97)


# --------------------------------------------------------------------------- registry, loader
def test_registered_family_and_pretrained_refused() -> None:
    for variant, builder in BUILDERS.items():
        assert _MODELS[f"dformerv2_{variant}"] is builder
        assert model_family(f"dformerv2_{variant}") == "dformerv2"
        with pytest.raises(ValueError, match="load_official_checkpoint"):
            builder(pretrained=True)
    assert model_family("dformer_base") == "dformer"
    with pytest.raises(ValueError, match="DFormerv2_Base_SUNRGBD.pth"):
        v2.dformerv2_base(pretrained=True)
    assert default_protocol("dformerv2") == "dformer"


def test_tiny_is_the_demos_unofficial_variant() -> None:
    """``dformerv2_tiny``: DFormer-Tiny's widths with DFormerv2's blocks, no official file."""
    from geomprompt.models import create_model

    model = create_model("dformerv2_tiny", decoder_channels=128)
    assert model_family("dformerv2_tiny") == "dformerv2"
    assert [s.blocks[0].Attention.num_heads for s in model.backbone.layers] == [2, 2, 4, 8]
    feats = model.backbone(torch.randn(1, 3, 64, 96), torch.randn(1, 1, 64, 96))
    assert [f.shape[1] for f in feats] == [32, 64, 128, 256]
    assert sum(p.numel() for p in model.parameters()) < 4_000_000  # ~1/9 of DFormerv2-S
    assert official_filename("dformerv2_tiny") is None
    assert not any(r.model == "dformerv2_tiny" for r in OFFICIAL_CHECKPOINTS.values())
    with pytest.raises(ValueError, match="not an official DFormerv2 variant.*train-segmenter"):
        v2.dformerv2_tiny(pretrained=True)


def test_official_checkpoint_records() -> None:
    for variant in VARIANTS:
        for dataset, k, suffix in (("sunrgbd", 37, "SUNRGBD"), ("nyuv2", 40, "NYU")):
            rec = OFFICIAL_CHECKPOINTS[f"dformerv2_{variant}.{dataset}"]
            assert rec.num_classes == k and rec.protocol == "dformer"
            assert rec.filename == f"DFormerv2_{variant.capitalize()}_{suffix}.pth"
            assert official_filename(rec.model, dataset) == rec.filename
            assert "MIT" in rec.licence and rec.note
    assert OFFICIAL_CHECKPOINTS["dformerv2_base.sunrgbd"].reported_miou == 52.8


def _official_file(path: Path, model: torch.nn.Module, wrapper: str | None = "model") -> Path:
    state = {f"module.{k}": v.clone() for k, v in model.state_dict().items()}
    torch.save(state if wrapper is None else {wrapper: state, "epoch": 7}, path)
    return path


def test_official_format_loads_strictly(tmp_path: Path) -> None:
    torch.manual_seed(1)
    source = v2.dformerv2_small(num_classes=40).eval()  # NYUv2 config: decoder 512
    path = _official_file(tmp_path / "DFormerv2_Small_NYU.pth", source)
    loaded = load_segmenter_model("dformerv2_small", path)  # class count and width from the file
    assert loaded.num_classes == 40 and loaded.rgb_order == "BGR"
    target = load_official_checkpoint(v2.dformerv2_small(num_classes=40), path)
    bare = load_official_checkpoint(
        v2.dformerv2_small(num_classes=40), _official_file(tmp_path / "bare.pth", source, None)
    )
    states = [m.state_dict() for m in (loaded, target, bare)]
    for k, v in source.state_dict().items():
        assert all(torch.equal(state[k], v) for state in states), k


def test_wrong_variant_class_count_and_family_are_named(tmp_path: Path) -> None:
    path = _official_file(tmp_path / "s.pth", v2.dformerv2_small(num_classes=37))

    def target(name: str, num_classes: int) -> torch.nn.Module:
        with torch.device("meta"):  # never loaded: the shapes differ
            return create_model(name, num_classes=num_classes)

    with pytest.raises(CheckpointError) as err:
        load_official_checkpoint(target("dformerv2_base", 37), path)
    assert "exactly like dformerv2_small with num_classes=37" in str(err.value)
    assert "mis-shaped" in str(err.value)
    with pytest.raises(CheckpointError, match="dformerv2_small with num_classes=37"):
        load_official_checkpoint(target("dformerv2_small", 13), path)
    with pytest.raises(CheckpointError, match="exactly like dformerv2_small"):
        load_official_checkpoint(target("dformer_tiny", 37), path)  # a v1 name for a v2 file


# --------------------------------------------------------------------------- wrapper, CLI
@pytest.mark.parametrize("num_classes", [37, 40])
def test_frozen_segmenter_feeds_the_official_convention(num_classes: int) -> None:
    torch.manual_seed(0)
    model = v2.dformerv2_small(num_classes=num_classes, decoder_channels=64)
    seg = FrozenSegmenter(model)
    assert seg.family == "dformerv2" and not any(p.requires_grad for p in seg.parameters())
    unit = torch.rand(1, 3, 64, 96)  # RGB in 0..1
    depth_u8 = torch.randint(0, 256, (1, 1, 64, 96)).float()
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    rgb = (unit - mean) / std  # the library's convention
    order = unit if num_classes == 37 else unit.flip(1)  # SUN RGB-D: RGB, NYUv2: BGR
    official_rgb = (order - mean) / std  # statistics by position, as the official dataloader
    official_depth = (depth_u8.expand(-1, 3, -1, -1) / 255 - 0.48) / 0.28
    with torch.no_grad():
        torch.manual_seed(5)
        ours = seg(rgb, depth=depth_u8)
        torch.manual_seed(5)
        by_hand = model(official_rgb, official_depth)
        torch.manual_seed(5)
        prompt = seg(rgb, prompt=official_depth)
    torch.testing.assert_close(ours, by_hand, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(prompt, by_hand, rtol=1e-4, atol=1e-5)


def test_cli_train_segmenter_then_eval(tmp_path: Path) -> None:
    from geomprompt.cli import main

    data = write_tiny_dataset(tmp_path / "data", n_train=4, n_test=2, size=(48, 64))
    run = tmp_path / "seg"
    code = main([
        "train-segmenter", "--data", str(data), "--segmenter", "dformerv2_small",
        "--decoder-channels", "32", "--epochs", "1", "--warmup-epochs", "1",
        "--batch-size", "2", "--effective-batch", "2", "--crop", "48x64", "--scales", "1.0",
        "--workers", "0", "--val-fraction", "0.25", "--device", "cpu", "--out", str(run),
        "--depth-prior-weight", "5",
    ])  # fmt: skip
    assert code == 0
    from safetensors.torch import load_file

    # every block's geometry prior started with depth weighted 5 (one step moves it by ~lr)
    state = load_file(str(run / "last" / "model.safetensors"))
    geo = [v for k, v in state.items() if k.endswith(".Geo.weight")]
    assert len(geo) >= 4
    assert all(abs(float(w[1]) - 5.0) < 0.01 and abs(float(w[0]) - 1.0) < 0.01 for w in geo)
    out = tmp_path / "gt.json"
    code = main([
        "eval", "--data", str(data), "--segmenter", "dformerv2_small",
        "--segmenter-checkpoint", str(run), "--depth-source", "gt", "--scales", "1.0",
        "--no-flip", "--workers", "0", "--no-progress", "--device", "cpu", "--out", str(out),
    ])  # fmt: skip
    assert code == 0
    result = json.loads(out.read_text())
    assert result["segmenter"] == "dformerv2_small" and result["num_images"] == 2
    assert result["protocol"] == "dformer"


# ------------------------------------------------------------------ values at batch 2, odd sizes
ODD = (65, 97)


def _tiny_with_fixed_bases() -> tuple[v2.DFormerv2, list]:
    """DFormerv2-Tiny (random weights) whose NMF bases are one fixed set for every image."""
    torch.manual_seed(0)
    model = v2.dformerv2_tiny(num_classes=5).eval()
    nmf = model.decode_head.hamburger.ham
    fixed = torch.rand((1, 1024, nmf.rank))  # cut to the head's width
    drawn = []

    def fixed_bases(batch, dim, device, dtype):
        drawn.append(batch)
        bases = torch.nn.functional.normalize(fixed[:, :dim], dim=1)
        return bases.to(device=device, dtype=dtype).expand(batch * nmf.num_groups, -1, -1)

    nmf.build_bases = fixed_bases
    return model, drawn


def test_batch2_at_an_odd_size_equals_the_two_images_alone() -> None:
    # sabotage: a batch-mixing break (the geometry prior of image 0 used for the whole batch)
    # changed image 1's features in the batch, not alone
    model, drawn = _tiny_with_fixed_bases()
    gen = torch.Generator().manual_seed(1)
    rgb, depth = torch.randn((2, 3, *ODD), generator=gen), torch.randn((2, 1, *ODD), generator=gen)
    with torch.no_grad():
        batched = (model(rgb, depth), *model.forward_features(rgb, depth))
        singles = [(model(rgb[i : i + 1], depth[i : i + 1]),
                    *model.forward_features(rgb[i : i + 1], depth[i : i + 1])) for i in range(2)]  # fmt: skip
    assert drawn == [2, 1, 1]
    for k, out in enumerate(batched):
        for i in range(2):
            ref = singles[i][k]
            assert ref.abs().max() > 0 and out[i : i + 1].shape == ref.shape
            torch.testing.assert_close(out[i : i + 1], ref, rtol=1e-4, atol=1e-5)
    assert not torch.allclose(batched[0][0], batched[0][1])  # two different images
    # the model's own drawn bases: the batch draws image 0's bases, then image 1's
    model = v2.dformerv2_tiny(num_classes=5).eval()
    with torch.no_grad():
        torch.manual_seed(3)
        both = model(rgb, depth)
        torch.manual_seed(3)
        one_by_one = torch.cat([model(rgb[i : i + 1], depth[i : i + 1]) for i in range(2)])
    torch.testing.assert_close(both, one_by_one, rtol=1e-4, atol=1e-5)


def test_odd_size_uses_every_pixel_and_upsamples_the_head_output() -> None:
    # sabotage: cropping odd sizes to even ones before the backbone left the last RGB row and
    # column without influence
    model, _ = _tiny_with_fixed_bases()
    gen = torch.Generator().manual_seed(2)
    rgb, depth = torch.randn((1, 3, *ODD), generator=gen), torch.randn((1, 1, *ODD), generator=gen)
    with torch.no_grad():
        logits = model(rgb, depth)
        feats = model.forward_features(rgb, depth)
        head = model.decode_head(feats[1:])
        last_row, last_col, corner = rgb.clone(), rgb.clone(), depth.clone()
        last_row[..., -1, :] += 3.0
        last_col[..., :, -1] -= 3.0
        corner[..., 48:, 72:] += 3.0  # the depth is read through a bilinear resize (no antialias)
        moved = {"last row": model(last_row, depth), "last column": model(last_col, depth),
                 "depth corner": model(rgb, corner)}  # fmt: skip
    # ceil(size / 2) per stride-2 step: 65x97 -> 17x25 (1/4) ... 3x4 (1/32); the head at 1/8
    assert [tuple(f.shape[-2:]) for f in feats] == [(17, 25), (9, 13), (5, 7), (3, 4)]
    assert head.shape[-2:] == (9, 13)
    expected = torch.nn.functional.interpolate(head, ODD, mode="bilinear", align_corners=False)
    torch.testing.assert_close(logits, expected, rtol=1e-5, atol=1e-6)
    for what, other in moved.items():
        assert (other - logits).abs().max() > 1e-4, what

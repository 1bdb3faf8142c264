"""The official-checkpoint loader, our checkpoint format and the model registry."""

import json
import re
from pathlib import Path

import pytest
import torch

from geomprompt.models import create_model, list_models
from geomprompt.models.io import CheckpointError, from_pretrained, save_pretrained
from geomprompt.models.official import (
    OFFICIAL_CHECKPOINTS,
    load_official_checkpoint,
    load_segmenter_model,
)

SEGMENTERS = [f"dformer_{s}" for s in ("tiny", "small", "base", "large")] + [
    f"geminifusion_mit_b{i}" for i in range(6)
]


def test_registry_lists_every_variant():
    names = list_models()
    for name in SEGMENTERS + ["geomprompt_vits16", "geomprompt_recovery_vits16"]:
        assert name in names


def test_unknown_model_names_the_choices():
    with pytest.raises(ValueError, match="dformer_tiny"):
        create_model("dformer_tiyn")


def _official_file(tmp_path: Path, model, wrapper: str, extra: dict) -> Path:
    state = {f"module.{k}": v.clone() for k, v in model.state_dict().items()}
    state.update({f"module.{k}": v for k, v in extra.items()})
    path = tmp_path / "official.pth"
    torch.save({wrapper: state, "optimizer": {}, "epoch": 3}, path)
    return path


@pytest.mark.parametrize(
    ("name", "wrapper", "extra"),
    [
        (
            "dformer_tiny",
            "model",
            {f"backbone.norm{i}.{p}": torch.ones(4) for i in range(4) for p in ("weight", "bias")},
        ),
        ("dformer_tiny", "state_dict", {}),
        (
            "geminifusion_mit_b0",
            "segmenter",
            {f"score_predictor.{i}.weight": torch.ones(2) for i in range(80)},
        ),
    ],
)
def test_official_round_trip(tmp_path, name, wrapper, extra):
    torch.manual_seed(1)
    source = create_model(name, num_classes=13).eval()
    path = _official_file(tmp_path, source, wrapper, extra)
    target = load_segmenter_model(name, path)  # class count read from the file
    assert target.num_classes == 13
    for k, v in source.state_dict().items():
        assert torch.equal(target.state_dict()[k], v), k


def test_bare_state_dict_loads(tmp_path):
    torch.manual_seed(1)
    source = create_model("dformer_tiny", num_classes=5)
    path = tmp_path / "bare.pth"
    torch.save(source.state_dict(), path)
    torch.manual_seed(2)
    target = create_model("dformer_tiny", num_classes=5)
    differ = [
        k for k, v in source.state_dict().items() if not torch.equal(target.state_dict()[k], v)
    ]
    assert differ  # the loaded weights below come from the file, not from the same seed
    loaded = load_official_checkpoint(target, path)
    assert loaded is target
    for k, v in source.state_dict().items():
        assert torch.equal(target.state_dict()[k], v), k


def test_truncated_file_error(tmp_path):
    source = create_model("dformer_tiny", num_classes=5)
    path = _official_file(tmp_path, source, "model", {})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="download complete"):
        load_official_checkpoint(create_model("dformer_tiny", num_classes=5), path)


def test_wrong_variant_is_named(tmp_path):
    path = _official_file(tmp_path, create_model("dformer_small", num_classes=37), "model", {})
    with pytest.raises(CheckpointError) as err:
        load_official_checkpoint(create_model("dformer_tiny", num_classes=37), path)
    msg = str(err.value)
    assert "exactly like dformer_small with num_classes=37" in msg
    assert "missing" in msg and "mis-shaped" in msg


def test_wrong_class_count_is_named(tmp_path):
    path = _official_file(
        tmp_path, create_model("geminifusion_mit_b0", num_classes=40), "segmenter", {}
    )
    with pytest.raises(CheckpointError, match="geminifusion_mit_b0 with num_classes=40"):
        load_official_checkpoint(create_model("geminifusion_mit_b0", num_classes=37), path)


def test_undocumented_extra_key_is_refused(tmp_path):
    source = create_model("dformer_tiny", num_classes=5)
    path = _official_file(tmp_path, source, "model", {"backbone.extra.weight": torch.ones(1)})
    with pytest.raises(CheckpointError, match="unexpected \\(1\\)"):
        load_official_checkpoint(create_model("dformer_tiny", num_classes=5), path)


def test_own_format_round_trip_and_run_folder(tmp_path):
    model = create_model("dformer_tiny", num_classes=7)
    save_pretrained(model, tmp_path / "run" / "best", note="x")
    back = from_pretrained(tmp_path / "run")  # a run folder resolves to best/
    assert back.num_classes == 7
    for k, v in model.state_dict().items():
        assert torch.equal(back.state_dict()[k], v)
    with pytest.raises(CheckpointError, match="asked for"):
        load_segmenter_model("dformer_small", tmp_path / "run")


def test_missing_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_segmenter_model("dformer_tiny", tmp_path / "nope.pth")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError):
        from_pretrained(tmp_path / "empty")


def test_official_registry_records():
    rec = OFFICIAL_CHECKPOINTS["dformer_base.sunrgbd"]
    assert rec.filename == "SUNRGBD_DFormer_Base.pth" and rec.num_classes == 37
    assert rec.reported_miou == 51.2
    for rec in OFFICIAL_CHECKPOINTS.values():
        assert rec.model in list_models()


# ------------------------------------------------------------------ MiT against the paper
#: The MiT encoders as the SegFormer paper states them (Xie et al., NeurIPS 2021, appendix
#: "Mix Transformer encoders"): channels C1..C4 and layers L1..L4 of the four stages. Written
#: here, not read from the project's configuration table, so that a wrong entry there fails.
SEGFORMER_MIT = {
    "mit_b0": ((32, 64, 160, 256), (2, 2, 2, 2)),
    "mit_b1": ((64, 128, 320, 512), (2, 2, 2, 2)),
    "mit_b2": ((64, 128, 320, 512), (3, 4, 6, 3)),
    "mit_b3": ((64, 128, 320, 512), (3, 4, 18, 3)),
    "mit_b4": ((64, 128, 320, 512), (3, 8, 27, 3)),
    "mit_b5": ((64, 128, 320, 512), (3, 6, 40, 3)),
}
#: The key manifest the official GeminiFusion code gives MiT-B3 (tests/fixtures/parity).
B3_OFFICIAL = Path(__file__).parent / "fixtures" / "parity" / "geminifusion_mit_b3_sunrgbd.json"
_BLOCK = re.compile(r"^encoder\.block(\d)\.(\d+)\.")


def _meta_shapes(variant: str, num_classes: int) -> dict[str, tuple[int, ...]]:
    with torch.device("meta"):
        model = create_model(f"geminifusion_{variant}", num_classes=num_classes)
    return {k: tuple(v.shape) for k, v in model.state_dict().items()}


def _stage_blocks(shapes: dict[str, tuple[int, ...]]) -> dict[int, set[int]]:
    blocks: dict[int, set[int]] = {}
    for key in shapes:
        m = _BLOCK.match(key)
        if m:
            blocks.setdefault(int(m.group(1)), set()).add(int(m.group(2)))
    return blocks


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for d in shape:
        n *= d
    return n


@pytest.mark.parametrize("variant", sorted(SEGFORMER_MIT))
def test_mit_stages_have_the_paper_s_widths_and_depths(variant):
    dims, depths = SEGFORMER_MIT[variant]
    shapes = _meta_shapes(variant, 37)
    blocks = _stage_blocks(shapes)
    assert [len(blocks[s]) for s in (1, 2, 3, 4)] == list(depths)
    assert all(blocks[s] == set(range(depths[s - 1])) for s in (1, 2, 3, 4))
    widths = [shapes[f"encoder.patch_embed{s}.proj.module.weight"][0] for s in (1, 2, 3, 4)]
    assert widths == list(dims)


@pytest.mark.parametrize("variant", ["mit_b1", "mit_b2", "mit_b4", "mit_b5"])
def test_mit_key_and_parameter_counts_follow_from_the_official_b3(variant):
    """B1/B2/B4/B5 have B3's widths (the paper): their keys and parameters are the official
    B3 manifest's, plus or minus whole blocks of each stage, as many as the paper's depths
    differ."""
    official = json.loads(B3_OFFICIAL.read_text())
    ref = {k: tuple(v) for k, v in official["keys"].items()}
    assert len(ref) == 1159  # the official release
    per_block: dict[int, tuple[int, int]] = {}  # stage -> (keys, parameters) of one block
    for stage in (1, 2, 3, 4):
        block0 = [k for k in ref if k.startswith(f"encoder.block{stage}.0.")]
        per_block[stage] = (len(block0), sum(_numel(ref[k]) for k in block0))
    b3_depths = SEGFORMER_MIT["mit_b3"][1]
    depths = SEGFORMER_MIT[variant][1]
    keys = len(ref) + sum(
        (d - d3) * per_block[s][0] for s, d, d3 in zip((1, 2, 3, 4), depths, b3_depths)
    )
    params = sum(_numel(v) for v in ref.values())
    params += sum((d - d3) * per_block[s][1] for s, d, d3 in zip((1, 2, 3, 4), depths, b3_depths))
    shapes = _meta_shapes(variant, official["num_classes"])
    assert len(shapes) == keys
    assert sum(_numel(v) for v in shapes.values()) == params
    outside = {k: v for k, v in shapes.items() if not _BLOCK.match(k)}
    assert outside == {k: v for k, v in ref.items() if not _BLOCK.match(k)}

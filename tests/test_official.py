"""The official-checkpoint loader, our checkpoint format and the model registry."""

from pathlib import Path

import pytest
import torch

from geomprompt.models import create_model, list_models
from geomprompt.models.io import CheckpointError, from_pretrained, save_pretrained
from geomprompt.models.official import (
    OFFICIAL_CHECKPOINTS,
    load_official_checkpoint,
    load_segmenter,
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
    target = load_segmenter(name, path)  # class count read from the file
    assert target.num_classes == 13
    for k, v in source.state_dict().items():
        assert torch.equal(target.state_dict()[k], v), k


def test_bare_state_dict_loads(tmp_path):
    source = create_model("dformer_tiny", num_classes=5)
    path = tmp_path / "bare.pth"
    torch.save(source.state_dict(), path)
    load_official_checkpoint(create_model("dformer_tiny", num_classes=5), path)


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
        load_segmenter("dformer_small", tmp_path / "run")


def test_missing_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_segmenter("dformer_tiny", tmp_path / "nope.pth")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError):
        from_pretrained(tmp_path / "empty")


def test_official_registry_records():
    rec = OFFICIAL_CHECKPOINTS["dformer_base.sunrgbd"]
    assert rec.filename == "SUNRGBD_DFormer_Base.pth" and rec.num_classes == 37
    assert rec.reported_miou == 51.2
    for rec in OFFICIAL_CHECKPOINTS.values():
        assert rec.model in list_models()

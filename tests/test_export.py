"""ONNX export: the tracing-friendly wrappers equal the real models, the graphs equal eager, the
graph with its segmenter gives predict's logits, and the command's checkpoint flags."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import yaml

from geomprompt.cli import main
from geomprompt.export.onnx import (
    PromptOnnxModel,
    SegmentOnnxModel,
    TraceableOps,
    TraceableViT,
    bicubic_aa_matrix,
    export_onnx,
    onnx_session,
    verify_onnx,
)
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.models.segmenter import FrozenSegmenter
from helpers import tiny_prompt, write_tiny_checkpoints


@pytest.mark.parametrize("n_in,n_out", [(4, 4), (4, 6), (4, 2), (30, 46), (30, 16), (14, 37)])
def test_bicubic_matrix_equals_torch_antialias(n_in, n_out):
    x = torch.randn(1, 5, n_in, n_in + 1)
    ref = F.interpolate(x, size=(n_out, n_out + 3), mode="bicubic", antialias=True)
    wh = bicubic_aa_matrix(n_in, torch.empty(n_out))
    ww = bicubic_aa_matrix(n_in + 1, torch.empty(n_out + 3))
    out = torch.einsum("ij,bcjl,kl->bcik", wh, x, ww)
    torch.testing.assert_close(out, ref, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("hw", [(60, 80), (15, 20), (7, 7), (9, 13)])
def test_traceable_adaptive_pool_equals_torch(hw):
    x = torch.randn(2, 3, *hw)
    with TraceableOps():
        out = F.adaptive_avg_pool2d(x, (7, 7))
    torch.testing.assert_close(out, F.adaptive_avg_pool2d(x, (7, 7)), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("hw", [(64, 64), (64, 96), (32, 48), (128, 80)])
def test_traceable_vit_equals_timm(hw):
    model = tiny_prompt()
    x = torch.randn(1, 3, *hw)
    with torch.no_grad():
        torch.testing.assert_close(
            TraceableViT(model.encoder)(x), model.encode_rgb(x), atol=1e-5, rtol=1e-5
        )


def test_prompt_graph_matches_eager_at_other_sizes(tmp_path):
    model = tiny_prompt()
    wrapper = PromptOnnxModel(model)
    path = export_onnx(wrapper, tmp_path / "prompt.onnx", example_hw=(64, 64))
    result = verify_onnx(path, wrapper, [(64, 64), (96, 128), (32, 48)])
    assert result["passed"], result
    # the graph against the real module, not only against the wrapper
    x = torch.randn(1, 3, 96, 64)
    out = onnx_session(path).run(None, {"rgb": x.numpy()})[0]
    with torch.no_grad():
        ref = model(x)[0].numpy()
    assert np.abs(out - ref).max() < 1e-4


def test_recovery_graph_takes_u8_depth(tmp_path):
    model = tiny_prompt("geomprompt_recovery_vits16")
    wrapper = PromptOnnxModel(model)
    path = export_onnx(wrapper, tmp_path / "rec.onnx", example_hw=(64, 64))
    assert [i.name for i in onnx_session(path).get_inputs()] == ["rgb", "depth"]
    assert verify_onnx(path, wrapper, [(64, 64), (96, 64)])["passed"]
    x, d = torch.randn(1, 3, 64, 96), torch.rand(1, 1, 64, 96) * 255
    out = onnx_session(path).run(None, {"rgb": x.numpy(), "depth": d.numpy()})[0]
    with torch.no_grad():
        ref = model.forward_u8(x, d)[0].numpy()
    assert np.abs(out - ref).max() < 1e-4


def test_segment_wrapper_equals_official_dformer_with_same_bases():
    """Fixed seeded bases = the official forward after torch.manual_seed(seed)."""
    model = tiny_prompt()
    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=4))
    wrapper = SegmentOnnxModel(model, seg, seed=7)
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        prompt = model(x)[0]
        torch.manual_seed(7)
        ref = seg(x, prompt=prompt)
        out = wrapper(x)
    torch.testing.assert_close(out, ref, atol=1e-4, rtol=1e-4)


def test_prompt_plus_geminifusion_graph_matches_eager(tmp_path):
    # (DFormer's graph is checked by test_cli_export_prompt_and_segmenter)
    wrapper = SegmentOnnxModel(
        tiny_prompt(), FrozenSegmenter(create_model("geminifusion_mit_b0", num_classes=4))
    )
    path = export_onnx(wrapper, tmp_path / "seg.onnx", example_hw=(64, 64))
    result = verify_onnx(path, wrapper, [(64, 64), (96, 128)])
    assert result["passed"], result
    assert all(c["argmax_agreement"] == 1.0 for c in result["checks"])


def test_recovery_dformer_graph_with_bases_input(tmp_path):
    wrapper = SegmentOnnxModel(
        tiny_prompt("geomprompt_recovery_vits16"),
        FrozenSegmenter(create_model("dformer_tiny", num_classes=4)),
        nmf_bases="input",
    )
    assert wrapper.input_names() == ["rgb", "depth", "nmf_bases"]
    path = export_onnx(wrapper, tmp_path / "rec_seg.onnx", example_hw=(64, 64))
    assert verify_onnx(path, wrapper, [(64, 64), (64, 128)])["passed"]


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    return write_tiny_checkpoints(tmp_path_factory.mktemp("ckpt"))


def test_cli_export_prompt_and_segmenter(checkpoints, tmp_path, capsys):
    out = tmp_path / "full.onnx"
    code = main(
        [
            "export",
            "--format",
            "onnx",
            "--prompt-checkpoint",
            str(checkpoints / "prompt"),
            "--segmenter",
            "dformer_tiny",
            "--segmenter-checkpoint",
            str(checkpoints / "seg"),
            "--example-size",
            "64x64",
            "--out",
            str(out),
        ]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert out.is_file() and "atol=" in text and "ok" in text and "FAILED" not in text
    cfg = yaml.safe_load((tmp_path / "full.config.yaml").read_text())  # the resolved config
    assert (cfg["segmenter"], cfg["seed"], cfg["nmf_bases"]) == ("dformer_tiny", 0, "fixed")
    # --seed 0 fixes the NMF bases predict draws: the graph gives the Pipeline's logits
    from geomprompt.data.transforms import normalize_rgb
    from geomprompt.predict import Pipeline

    pipe = Pipeline.from_checkpoints(
        segmenter="dformer_tiny",
        segmenter_checkpoint=checkpoints / "seg",
        prompt_checkpoint=checkpoints / "prompt",
        device="cpu",
    )
    rgb = np.random.default_rng(5).integers(0, 255, (64, 96, 3), dtype=np.uint8)
    graph = onnx_session(out).run(None, {"rgb": normalize_rgb(rgb)[None].numpy()})[0][0]
    np.testing.assert_allclose(graph, pipe(rgb).logits.numpy(), atol=1e-4, rtol=1e-4)


def test_cli_export_rejects_prompt_for_another_segmenter(checkpoints, tmp_path, capsys):
    save_pretrained(create_model("geminifusion_mit_b0", num_classes=4), tmp_path / "gf")
    code = main(
        [
            "export",
            "--prompt-checkpoint",
            str(checkpoints / "prompt"),
            "--segmenter",
            "geminifusion_mit_b0",
            "--segmenter-checkpoint",
            str(tmp_path / "gf"),
            "--out",
            str(tmp_path / "x.onnx"),
        ]
    )
    assert code == 2
    assert "trained for the frozen segmenter dformer_tiny" in capsys.readouterr().err


def test_cli_export_rejects_bad_example_size(checkpoints, tmp_path, capsys):
    args = ["export", "--prompt-checkpoint", str(checkpoints / "prompt"), "--out", "x.onnx"]
    assert main([*args, "--example-size", "60x64"]) == 2
    assert "multiples of 32" in capsys.readouterr().err


def test_cli_export_recovery_checkpoint(checkpoints, tmp_path, capsys):
    base = ["export", "--example-size", "64x64", "--no-verify"]
    out = tmp_path / "rec.onnx"
    assert main([*base, "--recovery-checkpoint", str(checkpoints / "rec"), "--out", str(out)]) == 0
    assert [i.name for i in onnx_session(out).get_inputs()] == ["rgb", "depth"]
    assert (tmp_path / "rec.config.yaml").is_file()
    assert "deprecated" not in capsys.readouterr().err
    # exactly one of the two flags
    both = ["--prompt-checkpoint", str(checkpoints / "prompt")]
    both += ["--recovery-checkpoint", str(checkpoints / "rec")]
    assert main([*base, *both, "--out", str(out)]) == 2
    assert "exactly one of --prompt-checkpoint" in capsys.readouterr().err
    assert main([*base, "--out", str(out)]) == 2
    assert "exactly one of --prompt-checkpoint" in capsys.readouterr().err
    # a GeomPrompt checkpoint is not a Recovery one
    wrong = ["--recovery-checkpoint", str(checkpoints / "prompt"), "--out", str(out)]
    assert main([*base, *wrong]) == 2
    assert "pass it as --prompt-checkpoint" in capsys.readouterr().err


def test_cli_export_recovery_as_prompt_checkpoint_is_refused(checkpoints, tmp_path, capsys):
    out = tmp_path / "old.onnx"
    args = ["export", "--prompt-checkpoint", str(checkpoints / "rec"), "--out", str(out)]
    assert main([*args, "--example-size", "64x64", "--no-verify"]) == 2
    assert "pass it as --recovery-checkpoint" in capsys.readouterr().err
    assert not out.exists()

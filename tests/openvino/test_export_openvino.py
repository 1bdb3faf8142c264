"""OpenVINO backend: graphs equal eager, NNCF INT8 keeps attention fused, the export command,
and Pipeline(backend=...) gives the torch pipeline's logits."""

from __future__ import annotations

import numpy as np
import pytest

from geomprompt import runtime
from geomprompt.cli import main
from geomprompt.export import openvino as gov
from geomprompt.export.onnx import PromptOnnxModel, SegmentOnnxModel, _example_inputs
from geomprompt.export.runner import GraphRunner
from geomprompt.models import create_model
from geomprompt.models.segmenter import FrozenSegmenter
from helpers import tiny_prompt, write_tiny_checkpoints, write_tiny_dataset

pytest.importorskip("openvino")


def _inputs(wrapper, sizes):
    return [
        [t.numpy() for t in _example_inputs(wrapper, hw, 1, 5 + k)] for k, hw in enumerate(sizes)
    ]


@pytest.mark.parametrize("name", ["geomprompt_vits16", "geomprompt_recovery_vits16"])
def test_prompt_graph_equals_eager_at_other_sizes(name):
    wrapper = PromptOnnxModel(tiny_prompt(name))
    model = gov.to_openvino(wrapper, (64, 64))
    result = gov.verify_openvino(model, wrapper, _inputs(wrapper, [(64, 96), (96, 64)]))
    assert result["passed"], result
    assert all(c["max_abs_diff"] < 1e-5 for c in result["checks"])


def test_prompt_plus_geminifusion_graph_equals_eager():
    seg = FrozenSegmenter(create_model("geminifusion_mit_b0", num_classes=4))
    wrapper = SegmentOnnxModel(tiny_prompt(), seg)
    result = gov.verify_openvino(
        gov.to_openvino(wrapper, (64, 64)), wrapper, _inputs(wrapper, [(64, 96)])
    )
    assert result["passed"] and result["checks"][0]["argmax_agreement"] == 1.0, result


def test_calibration_inputs_from_data_or_the_generator(tmp_path):

    data = write_tiny_dataset(tmp_path / "d", n_train=2, n_test=1, size=(40, 50))
    frames = gov.calibration_inputs(["rgb", "depth"], data, 3, (64, 64))  # cycles the 2 frames
    assert len(frames) == 3 and frames[2][0].shape == (1, 3, 64, 64)
    np.testing.assert_array_equal(frames[0][1], frames[2][1])
    assert frames[0][1].shape == (1, 1, 64, 64) and frames[0][1].max() <= 255
    gen = gov.calibration_inputs(["rgb", "prompt"], None, 1, (32, 32))
    assert gen[0][1].shape == (1, 3, 32, 32)
    with pytest.raises(ValueError, match="nmf_bases input cannot be quantised"):
        gov.calibration_inputs(["rgb", "nmf_bases"], None, 1, (32, 32))


def test_bf16_is_refused_on_a_cpu_without_it(monkeypatch):
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: False)
    model = gov.to_openvino(PromptOnnxModel(tiny_prompt()), (64, 64))
    with pytest.raises(ValueError, match="needs a CPU with bf16 support"):
        GraphRunner(model, "openvino", "bf16")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    return write_tiny_checkpoints(tmp_path_factory.mktemp("ov_ckpt"))


def test_cli_export_openvino_int8_and_bad_flags(checkpoints, tmp_path, capsys):
    out = tmp_path / "gp.xml"
    args = ["export", "--format", "openvino", "--prompt-checkpoint", str(checkpoints / "prompt")]
    args += ["--example-size", "64x64"]
    assert main([*args, "--quantize", "int8", "--calibration-frames", "4", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert out.is_file() and out.with_suffix(".bin").is_file(), text
    assert (tmp_path / "gp.config.yaml").is_file() and "not judged" in text
    ir = out.read_text()  # quantised, with the fused attention kept in floating point
    assert 'type="FakeQuantize"' in ir and 'type="ScaledDotProductAttention"' in ir
    fp32 = gov.to_openvino(PromptOnnxModel(tiny_prompt()), (64, 64))
    x = gov.calibration_inputs(["rgb"], None, 1, (64, 64))[0][0]
    ref = GraphRunner(fp32, "openvino").run({"rgb": x})
    q = GraphRunner(out, "openvino").run({"rgb": x})
    assert 0 < float(np.abs(q - ref).max()) < 0.5 * float(np.abs(ref).max())  # 4 calibration frames
    # INT8 is an OpenVINO graph, accuracy-aware INT8 is judged through a segmenter
    bad = ["export", "--prompt-checkpoint", str(checkpoints / "prompt"), "--out", "x.onnx"]
    assert main([*bad, "--quantize", "int8"]) == 2
    assert "--quantize int8 needs --format openvino" in capsys.readouterr().err
    assert main([*args, "--quantize", "int8", "--max-drop", "0.01", "--out", "y.xml"]) == 2
    assert "--max-drop (accuracy-aware INT8) needs" in capsys.readouterr().err


@pytest.mark.parametrize("backend", ["openvino", "onnxruntime"])
def test_pipeline_backends_give_the_torch_logits(checkpoints, backend):
    from geomprompt.predict import Pipeline

    kw = {
        "segmenter": "dformer_tiny",
        "segmenter_checkpoint": checkpoints / "seg",
        "prompt_checkpoint": checkpoints / "prompt",
        "recovery_checkpoint": checkpoints / "rec",
        "device": "cpu",
    }
    if backend == "onnxruntime":  # Recovery's graph: the openvino case
        kw["recovery_checkpoint"] = None
    ref, pipe = Pipeline.from_checkpoints(**kw), Pipeline.from_checkpoints(**kw, backend=backend)
    graphs = {"prompt", "segmenter"} | ({"recovery"} if backend == "openvino" else set())
    assert pipe.info["backend"] == backend and set(pipe._graphs) == graphs
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 255, (64, 96, 3), dtype=np.uint8)
    depth = rng.integers(0, 255, (64, 96), dtype=np.uint8)
    for d in (None, depth) if backend == "openvino" else (None,):
        a, b = ref(rgb, d), pipe(rgb, d)
        assert a.depth_source == b.depth_source
        np.testing.assert_allclose(b.logits.numpy(), a.logits.numpy(), atol=1e-4, rtol=1e-4)
    with pytest.raises(ValueError, match="runs fp32"):
        Pipeline.from_checkpoints(**kw, backend="onnxruntime", precision="bf16")

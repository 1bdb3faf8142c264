"""Bench and export against answers worked out by hand: made-up latencies with known ratios, the
keep rule at its boundary, the judge's INT8 calibration frames, the INT8 OpenVINO graph's
agreement rule on held-out frames (graphs stood in for, so no OpenVINO is needed), and the bf16
autocast path running in bf16."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from helpers import tiny_prompt, write_tiny_dataset


def _models() -> dict:
    return {
        "geomprompt": {"latency_ms": {"median": 10.0, "min": 8.0}, "input_hw": [64, 64]},
        "da2_vitb": {
            "latency_ms": {"median": 85.0, "min": 60.0},
            "input_hw": [70, 70],
            "label": "DA2 ViT-B",
        },  # fmt: skip
        "geomprompt_fastest": {
            "path": "ort",
            "speedup_vs_eager_fp32": 2.5,
            "latency_ms": {"median": 4.0},
            "input_hw": [64, 64],
        },  # fmt: skip
    }


def test_ratios_summary_and_table_of_made_up_latencies():
    # sabotage: the ratio inverted (gp / value) gave 0.118 for 85 ms over 10 ms
    from geomprompt.benchmark.report import markdown_table, ratios, summary

    models = _models()
    r = ratios(models)
    assert r == pytest.approx({"da2_vitb_over_geomprompt": 8.5, "da2_vitb_over_geomprompt_min": 7.5,
                               "eager_fp32_over_fastest": 2.5})  # fmt: skip
    report = {"models": models, "ratios": r, "precision": "fp32", "frame": None,
              "health_check": {"ratio": 0.004, "health_check_ms": 0.4, "geomprompt_ms": 100.0,
                               "size": [64, 64]}, "device": "cpu", "frame_hw": [64, 64],
              "runs": 3, "warmup": 1, "fast_paths": {}}  # fmt: skip
    s = summary(report)
    assert s["da2_vitb_over_geomprompt"] == 8.5 and s["health_check_share"] == 0.004
    assert "DA2 ViT-B takes 8.50 times as long as GeomPrompt (fp32)." in s["lines"]
    assert any("0.40% of GeomPrompt's time" in line for line in s["lines"])
    table = markdown_table(report)
    assert "0.4 ms, 0.40% of GeomPrompt's 100.0 ms" in table
    row = next(line for line in table.splitlines() if "DA2 ViT-B" in line)
    assert row.endswith("| 85.0 | - | - | 8.50 |"), row


def test_a_path_is_kept_from_exactly_99_percent_agreement():
    # sabotage: `>= min_agreement` -> `> min_agreement` dropped the 0.99 path; the threshold
    # KEEP_MIN_AGREEMENT = 0.98 kept the 0.985 one
    from geomprompt.benchmark.compare import finish_fast_paths

    paths = {n: {"description": n, "seg_agreement": a}
             for n, a in (("eager_fp32", 1.0), ("edge", 0.99), ("below", 0.985))}  # fmt: skip
    times = {"fast:eager_fp32": [10.0], "fast:edge": [9.0], "fast:below": [5.0]}
    fastest = finish_fast_paths(paths, times)
    assert (paths["edge"]["kept"], paths["below"]["kept"]) == (True, False)
    assert fastest["path"] == "edge" and fastest["min_agreement"] == 0.99
    assert fastest["speedup_vs_eager_fp32"] == pytest.approx(10 / 9)


def test_judge_calibrates_int8_on_its_own_train_frames(tmp_path, monkeypatch):
    # sabotage: judge_paths calibrating on the scene generator (data None) gave other frames
    import geomprompt.benchmark.fast as fast
    from geomprompt.benchmark.judge import Judge, judge_paths
    from geomprompt.export.openvino import calibration_inputs
    from geomprompt.models import create_model
    from geomprompt.models.segmenter import FrozenSegmenter

    data = write_tiny_dataset(tmp_path / "data", n_train=3, n_test=1, size=(64, 64), seed=2)
    prompt = tiny_prompt().eval()
    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=4)).eval()
    frames = [(torch.randn(1, 3, 64, 64), torch.randint(0, 4, (64, 64)))]
    judge = Judge(tmp_path, "dformer_tiny", seg, prompt, frames, data, ["a", "b", "c", "d"])
    seen = {}

    def spy(name, module, example, calibration=None, **kw):
        seen[name] = calibration
        return lambda rgb: module(rgb)[0]

    monkeypatch.setattr(fast, "build_fast_path", spy)
    res = judge_paths(judge, ["openvino_int8"], calibration_frames=2)
    assert res["openvino_int8"]["agreement"] == 1.0  # the spy's path is eager itself
    expected = calibration_inputs(["rgb"], data, 2, (64, 64))
    got = seen["openvino_int8"]
    assert len(got) == 2 and all(np.array_equal(a[0], b[0]) for a, b in zip(got, expected))


class _Graph:
    """Stands in for an OpenVINO graph: eager output with ``flip`` of the pixels' argmax moved
    to another class; records the inputs it ran on."""

    def __init__(self, wrapper, names, flip: float, seen: list):
        self.wrapper, self.input_names, self.flip, self.seen = wrapper, names, flip, seen

    def run(self, feed: dict) -> np.ndarray:
        self.seen.append(feed["rgb"])
        with torch.no_grad():
            out = self.wrapper(*[torch.from_numpy(feed[n]) for n in self.input_names]).numpy()
        k = out.shape[1]
        flat = out.reshape(k, -1)  # batch 1
        moved = np.arange(int(round(self.flip * flat.shape[1])))
        top = flat[:, moved].argmax(0)
        flat[(top + 1) % k, moved] = flat[:, moved].max(0) + 1.0
        return flat.reshape(out.shape)


@pytest.mark.parametrize("flip, kept", [(0.02, False), (0.005, True)])
def test_int8_graph_kept_only_at_99_percent_on_held_out_frames(tmp_path, monkeypatch, flip, kept):
    # sabotage: INT8_MIN_AGREEMENT = 0.0 kept the 98% graph; verifying on the calibration
    # frames (held_out -> calib) showed the graph frames it was calibrated on
    import geomprompt.export.openvino as gov
    import geomprompt.export.runner as runner
    from geomprompt.export.config import ExportConfig
    from geomprompt.export.onnx import SegmentOnnxModel
    from geomprompt.export.openvino_cli import export_openvino
    from geomprompt.models import create_model
    from geomprompt.models.segmenter import FrozenSegmenter

    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=4)).eval()
    wrapper = SegmentOnnxModel(tiny_prompt(), seg).eval()
    names = wrapper.input_names()
    calibrated, seen = [], []

    def save(model, path):
        Path(path).write_text(model)
        Path(path).with_suffix(".bin").write_text("")
        return Path(path)

    monkeypatch.setattr(gov, "to_openvino", lambda *a, **k: "fp32 graph")
    monkeypatch.setattr(gov, "quantize_int8", lambda m, calib, *a: calibrated.extend(calib) or "q")
    monkeypatch.setattr(gov, "save_openvino", save)
    monkeypatch.setattr(runner, "GraphRunner", lambda *a, **k: _Graph(wrapper, names, flip, seen))
    cfg = ExportConfig(format="openvino", quantize="int8", calibration_frames=4,
                       out=str(tmp_path / "g.xml"), example_size="64x64")  # fmt: skip
    report = export_openvino(cfg, wrapper, tmp_path / "g.xml", (64, 64), say=lambda _: None)
    agreements = [c["argmax_agreement"] for c in report["verification"]["checks"]]
    assert agreements == pytest.approx([1 - flip] * 4, abs=1e-3)
    assert report["verification"]["passed"] is kept
    assert Path(report["path"]).name == ("g.xml" if kept else "g.failed.xml")
    assert (tmp_path / "g.xml").is_file() is kept
    held_out = gov.calibration_inputs(names, None, 4, (64, 64), start=4)
    assert len(calibrated) == 4 and len(seen) == 4
    assert all(np.array_equal(a, b[0]) for a, b in zip(seen, held_out))
    assert not any(np.array_equal(a, c[0]) for a in seen for c in calibrated)


def test_bf16_autocast_runs_in_bf16():
    # sabotage: the path without torch.autocast gave eager's prompt exactly (difference 0) and
    # float32 inside
    from geomprompt.benchmark.fast import build_fast_path

    model, rgb = tiny_prompt().eval(), torch.randn(1, 3, 64, 64)
    dtypes = set()
    linear = next(m for m in model.modules() if isinstance(m, torch.nn.Linear))
    handle = linear.register_forward_hook(lambda m, i, o: dtypes.add(o.dtype))
    with torch.inference_mode():
        ref = model(rgb)[0]
        dtypes.clear()
        out = build_fast_path("bf16_autocast", model, rgb)(rgb)
    handle.remove()
    assert dtypes == {torch.bfloat16}, dtypes
    diff = float((out - ref).abs().max())
    assert out.dtype == torch.float32 and 0 < diff <= 0.05, diff

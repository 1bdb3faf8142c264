"""Bench's OpenVINO paths, the trained-judge agreement and mIoU change, the whole-frame table and
the roofline (nothing is timed: latencies are only checked for shape and sign)."""

from __future__ import annotations

import pytest
import torch

from geomprompt.benchmark.config import BenchConfig
from geomprompt.benchmark.fast import build_fast_path
from geomprompt.benchmark.frame import frame_markdown
from geomprompt.benchmark.judge import judge_paths, load_judge
from geomprompt.benchmark.roofline import matmul_peak, openvino_matmul_peak, roofline
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from helpers import TINY_PROMPT, tiny_prompt, write_tiny_dataset
from test_bench import targets

pytest.importorskip("openvino")


def test_openvino_paths_agree_with_eager():
    model, rgb = tiny_prompt(), torch.randn(1, 3, 64, 96)
    with torch.inference_mode():
        ref = model(rgb)[0]
        fp32 = build_fast_path("openvino_fp32", model, rgb)
        assert (fp32(rgb) - ref).abs().max() < 1e-4
        assert (fp32.with_threads(1)(rgb) - ref).abs().max() < 1e-4  # the same graph, 1 thread
        calib = [[torch.randn(1, 3, 64, 96).numpy()] for _ in range(3)]
        int8 = build_fast_path("openvino_int8", model, rgb, calibration=calib)(rgb)
        assert int8.shape == ref.shape and 0 < (int8 - ref).abs().max() < 0.5


@pytest.fixture(scope="module")
def judge_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("judge")
    write_tiny_dataset(root / "data", n_train=4, n_test=3, size=(64, 64))
    torch.manual_seed(0)
    runs = root / "runs" / "dformer_tiny"
    save_pretrained(create_model("dformer_tiny", num_classes=4), runs / "segmenter")
    save_pretrained(
        tiny_prompt(), runs / "geomprompt", method="geomprompt", segmenter="dformer_tiny"
    )
    return root


def test_judge_scores_paths_against_eager(judge_dir, tmp_path):
    judge = load_judge(judge_dir)
    assert judge.segmenter_name == "dformer_tiny" and len(judge.frames) == 3
    res = judge_paths(judge, ["eager_fp32", "bf16_weights"], calibration_frames=2)
    exact = res["eager_fp32"]
    assert exact["agreement"] == 1.0 and exact["miou_change"] == 0.0
    assert exact["max_abs_prompt_diff"] == 0.0 and 0 <= exact["miou_fp32"] <= 100
    low = res["bf16_weights"]
    assert low["max_abs_prompt_diff"] > 0 and 0.0 <= low["agreement"] <= 1.0
    assert low["miou_change"] == pytest.approx(low["miou"] - low["miou_fp32"])
    with pytest.raises(FileNotFoundError, match="geomprompt demo --out"):
        load_judge(tmp_path)


def test_matmul_peak_is_measured():
    assert matmul_peak(torch.float32, 1, n=128, repeats=2) > 0
    assert openvino_matmul_peak("fp32", 1, n=128, repeats=2) > 0
    assert openvino_matmul_peak("int8", 1, n=128, repeats=2) > 0
    with pytest.raises(ValueError, match="choose fp32 or int8"):
        openvino_matmul_peak("fp16", 1)


def test_roofline_fractions_and_ceiling():
    """Each path against the peak of its precision; the ceiling is the best peak over eager's
    achieved rate (known answer: 10 GMACs in 500 ms = 20 GMAC/s)."""
    stages = {
        f"geomprompt:{p}": {"latency_ms": {"median": ms}}
        for p, ms in (("eager_fp32", 500.0), ("openvino_int8", 250.0), ("bf16_weights", 200.0))
    }
    stages["dformer_base:torch"] = {"latency_ms": {"median": 1000.0}}
    stages["unknown:torch"] = {"latency_ms": {"median": 1.0}}
    roof = roofline(stages, {"geomprompt": 10.0, "dformer_base": 40.0},
                    {"fp32": 40.0, "bf16": 2.0, "int8": 80.0})  # fmt: skip
    paths = roof["paths"]
    assert set(paths) == {"geomprompt:eager_fp32", "geomprompt:openvino_int8",
                          "geomprompt:bf16_weights", "dformer_base:torch"}  # fmt: skip
    assert paths["geomprompt:eager_fp32"]["fraction_of_peak"] == pytest.approx(0.5)
    assert paths["geomprompt:openvino_int8"] == {
        "achieved_gmacs": pytest.approx(40.0), "fraction_of_peak": pytest.approx(0.5),
        "peak": "int8"}  # fmt: skip
    assert paths["geomprompt:bf16_weights"]["fraction_of_peak"] == pytest.approx(25.0)
    assert paths["dformer_base:torch"]["peak"] == "fp32"
    assert roof["ceiling"] == {"peak": "int8", "eager_fp32_gmacs": pytest.approx(20.0),
                               "max_speedup": pytest.approx(4.0)}  # fmt: skip
    md = frame_markdown({"threads": {}, "roofline": {"1": roof}})
    assert "80.0 GMAC/s int8" in md[-2] and "at most 4.00x" in md[-1]
    assert "ceiling" not in roofline({"x:eager_fp32": stages["dformer_base:torch"]}, {"x": 1.0},
                                     {"fp32": 1.0, "bf16": 1.0})  # fmt: skip


def test_tiny_bench_with_judge_and_whole_frame(judge_dir):
    from geomprompt.benchmark.bench import run_bench

    tiny_da2 = {"hidden_size": 32, "heads": 2, "neck": [8, 16, 32, 32], "fusion": 8}
    tiny_da2.update(input_side=42, hf_id=None)
    overrides = {
        "geomprompt": {"kwargs": TINY_PROMPT},
        "da2_vits": tiny_da2,
        "da2_vitb": tiny_da2,
        "dformer_base": {"model": "dformer_tiny", "kwargs": {"num_classes": 4}},
    }
    cfg = BenchConfig(
        models=["geomprompt", "geomprompt_fastest", "da2_vitb", "dformer_base"],
        size="64x64",
        runs=1,
        warmup=0,
        fast_paths=["openvino_fp32"],
        judge=str(judge_dir),
        frame_threads=["1"],
        frame_runs=1,
    )
    report = run_bench(cfg, overrides=overrides)
    assert report["judge"]["segmenter"] == "dformer_tiny"
    ov = report["fast_paths"]["openvino_fp32"]
    assert ov["judge"]["agreement"] > 0.99 and abs(ov["judge"]["miou_change"]) < 0.5
    assert ov["seg_agreement"] == ov["judge"]["agreement"] and "seg_agreement_random" in ov
    stages = report["frame"]["threads"]["1"]["stages"]
    assert {f"da2_vitb:{n}" for n in ("eager_fp32", "openvino_fp32", "openvino_int8")} <= set(
        stages
    )
    # the whole frame: each stage alone, prompt + segmenter end to end, the roofline
    frame = report["frame"]
    block = frame["threads"]["1"]
    assert {"geomprompt:eager_fp32", "dformer_base:torch", "dformer_base:openvino"} <= set(
        block["stages"]
    )
    gp_rows = [r for r in block["frames"] if r["depth"] == "geomprompt"]
    assert {r["path"] for r in gp_rows} >= {"eager_fp32"} and len(gp_rows) >= 2
    assert all(r["end_to_end_ms"]["median"] > 0 for r in block["frames"])
    roof = frame["roofline"]["1"]
    assert min(roof["peak_gmacs"][k] for k in ("fp32", "bf16", "int8")) > 0
    assert 0 < roof["paths"]["geomprompt:eager_fp32"]["fraction_of_peak"]
    assert roof["paths"]["da2_vitb:openvino_int8"]["peak"] == "int8"
    assert roof["ceiling"]["max_speedup"] == pytest.approx(
        max(roof["peak_gmacs"].values()) / roof["paths"]["geomprompt:eager_fp32"]["achieved_gmacs"]
    )
    assert "Roofline, 1 thread(s)" in "\n".join(frame_markdown(frame))
    summary = report["frame"]["summary"]["dformer_base"]
    assert summary["da2_over_geomprompt"] == pytest.approx(
        summary["da2_vitb_ms"] / summary["geomprompt_ms"]
    )
    assert report["ratios"]["e2e_da2_vitb_over_geomprompt_dformer_base"] > 0
    checks = targets(report)
    assert {
        "fastest_5x_faster_than_eager_fp32",
        "e2e_geomprompt_dformer_base_faster_than_da2_vitb",
        "cpu_ceiling_allows_5x",
    } <= set(checks)
    assert checks["cpu_ceiling_allows_5x"] == (roof["ceiling"]["max_speedup"] >= 5.0)
    assert {"fastest_judged_agreement_99", "fastest_demo_miou_change_at_most_0_5"} <= set(checks)
    md = report["markdown"]
    assert "Whole frame" in md and "Roofline" in md and "judged agreement" in md
    assert "Ceiling, 1 thread(s)" in md
    summary = report["summary"]
    assert summary["ceiling_max_speedup"] == roof["ceiling"]["max_speedup"]
    assert summary["ceiling_threads"] == 1
    assert summary["e2e_da2_vitb_over_geomprompt_dformer_base"] == summary_ratio(report)
    assert "This CPU's ceiling for any path" in md and "checks" not in report


def summary_ratio(report):
    return report["frame"]["summary"]["dformer_base"]["da2_over_geomprompt"]

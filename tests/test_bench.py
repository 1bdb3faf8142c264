"""Benchmark: operation counting, memory tracking, fast paths agree with eager, a tiny run's JSON.

Nothing here is timed: latency values are only checked for shape and sign.
"""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from geomprompt.benchmark import DEFAULT_MODELS
from geomprompt.benchmark.bench import run_bench
from geomprompt.benchmark.config import BenchConfig
from geomprompt.benchmark.fast import build_fast_path
from geomprompt.benchmark.flops import count_ops, peak_memory
from geomprompt.benchmark.rows import input_sizes
from geomprompt.benchmark.timing import latency_stats, time_interleaved
from geomprompt.cli import main
from geomprompt.models import create_model

TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64, "residual_scale": 80.0}


def targets(report: dict) -> dict[str, bool]:
    """The project's performance targets, computed from a bench JSON (bench itself reports the
    measurements, not these thresholds): each present when the run measured what it needs."""
    r, models, out = report["ratios"], report["models"], {}
    if report["precision"] == "fp32":
        for key in ("da2_vitb", "da2_vitb_plain_attn"):
            if f"{key}_over_geomprompt" in r:
                out[f"geomprompt_8x_faster_than_{key}"] = r[f"{key}_over_geomprompt"] >= 8.0
    fastest = models.get("geomprompt_fastest")
    if fastest:
        speedup = fastest["speedup_vs_eager_fp32"]
        out["fastest_2_5x_faster_than_eager_fp32"] = speedup >= 2.5
        out["fastest_5x_faster_than_eager_fp32"] = speedup >= 5.0
        out["fastest_seg_agreement_99"] = (fastest.get("seg_agreement") or 0.0) >= 0.99
        judged = fastest.get("judge")
        if judged and "agreement" in judged:
            out["fastest_judged_agreement_99"] = judged["agreement"] >= 0.99
            out["fastest_demo_miou_change_at_most_0_5"] = abs(judged["miou_change"]) <= 0.5
        roofs = (report.get("frame") or {}).get("roofline") or {}
        if roofs:
            roof = roofs.get(str(report["threads"])) or roofs[max(roofs, key=int)]
            if "ceiling" in roof:  # can any path doing GeomPrompt's multiply-adds reach 5x here?
                out["cpu_ceiling_allows_5x"] = roof["ceiling"]["max_speedup"] >= 5.0
    health = report.get("health_check")
    if health and health.get("ratio") is not None:
        out["health_check_at_most_5pct_of_geomprompt"] = health["ratio"] <= 0.05
    if "e2e_da2_vitb_over_geomprompt_dformer_base" in r:
        out["e2e_geomprompt_dformer_base_faster_than_da2_vitb"] = (
            r["e2e_da2_vitb_over_geomprompt_dformer_base"] > 1.0
        )
    return out


class _Toy(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)
        self.bn = nn.BatchNorm2d(8)
        self.fc = nn.Linear(8, 16)
        self.ln = nn.LayerNorm(16)

    def forward(self, x):
        y = self.bn(self.conv(x))  # (1,8,10,12)
        t = self.ln(self.fc(y.flatten(2).transpose(1, 2)))  # (1,120,16)
        q = t.view(1, 2, 120, 8)
        a = F.scaled_dot_product_attention(q, q, q)
        up = F.interpolate(y, scale_factor=2, mode="bilinear", align_corners=False)
        return a.sum() + up.sum() + torch.bmm(t, t.transpose(1, 2)).sum()


def test_counts_follow_fvcore_rules():
    c = count_ops(_Toy().eval(), torch.randn(1, 3, 10, 12))
    conv = 8 * 10 * 12 * 3 * 9
    bn = 8 * 10 * 12 * 2
    fc = 120 * 8 * 16
    ln = 120 * 16 * 5
    up = 4 * 8 * 20 * 24
    bmm = 120 * 16 * 120
    assert c.macs == conv + bn + fc + ln + up + bmm
    assert c.attention_macs == 2 * (2 * 120 * 120 * 8)
    assert c.macs_with_attention == c.macs + c.attention_macs
    assert c.torch_flops > 2 * (conv + fc + bmm) - 1


def test_geomprompt_counts_match_the_paper():
    """44.0 G without attention (paper, Table 3), 66.6 G with, at 544x736; 23.41 M params.

    See docs/prompt_modules.md, "Sizes".
    """
    model = create_model("geomprompt_vits16").eval()
    c = count_ops(model, torch.randn(1, 3, 544, 736))
    assert round(c.macs / 1e9, 1) == 44.0
    assert round(c.macs_with_attention / 1e9, 1) == 66.6
    assert round(sum(p.numel() for p in model.parameters()) / 1e6, 2) == 23.41


def test_peak_memory_tracks_intermediates():
    lin = nn.Linear(256, 1024)
    x = torch.randn(512, 256)
    mem = peak_memory(lambda t: F.relu(lin(t)) + 1, x, module=lin)
    out_mb = 512 * 1024 * 4 / 2**20
    weights_mb = (256 * 1024 + 1024) * 4 / 2**20
    # two (512,1024) intermediates are alive at once (relu output and the +1 result)
    assert mem["peak_mem_mb"] >= weights_mb + 2 * out_mb
    assert mem["peak_mem_mb"] < weights_mb + 4 * out_mb + 1


@pytest.mark.parametrize("name", ["geomprompt_vits16", "geomprompt_recovery_vits16"])
def test_fast_paths_agree_with_eager(name, tmp_path):
    torch.manual_seed(0)
    model = create_model(name, **TINY).eval()
    with torch.no_grad():
        for p in model.parameters():
            if not p.any():
                p.normal_(0, 0.05)
    rgb = torch.randn(1, 3, 64, 96)
    depth = model.normalise_depth(torch.rand(1, 1, 64, 96) * 255) if model.is_recovery else None
    with torch.inference_mode():
        ref = (model(rgb) if depth is None else model(rgb, depth))[0]
        tolerances = {"channels_last": 1e-4, "onnxruntime": 1e-4, "bf16_autocast": 0.05}
        tolerances["bf16_weights"] = 0.05
        for path, tol in tolerances.items():
            fn = build_fast_path(path, model, rgb, workdir=tmp_path)
            out = fn(rgb) if depth is None else fn(rgb, depth)
            assert out.dtype == torch.float32 and out.shape == ref.shape
            assert (out - ref).abs().max() <= tol, path
            if path.startswith("bf16"):  # really in bf16: not eager's prompt bit for bit
                assert (out - ref).abs().max() > 0, path
        # the whole-frame table re-makes the engine per thread count (a session built for all
        # cores once timed its "1 thread" row on both)
        ort = build_fast_path("onnxruntime", model, rgb, workdir=tmp_path, threads=2)
        assert ort.runner._session.get_session_options().intra_op_num_threads == 2
        one = ort.with_threads(1)
        assert one.runner._session.get_session_options().intra_op_num_threads == 1
        assert one.runner.graph == ort.runner.graph  # the same graph file, not exported again
        args = (rgb,) if depth is None else (rgb, depth)
        assert torch.allclose(one(*args), ort(*args), atol=1e-6)
    assert any(p.is_floating_point() and p.dtype == torch.float32 for p in model.parameters())


def test_latency_helpers():
    calls = {"a": 0, "b": 0}

    def bump(k):
        calls[k] += 1

    times = time_interleaved(
        {"a": lambda: bump("a"), "b": lambda: bump("b")}, 3, 1, torch.device("cpu")
    )
    assert calls == {"a": 4, "b": 4} and all(len(v) == 3 for v in times.values())
    stats = latency_stats([5.0, 1.0, 3.0, 2.0, 4.0])
    assert stats["median"] == 3.0 and stats["min"] == 1.0 and stats["p90"] == 5.0


def test_a_path_is_kept_only_if_faster_and_agreeing():
    """Keep only what is faster and agrees: a faster path under 99% agreement (the INT8 graph
    judged 90.6% through a trained segmenter) is not kept and not the fastest."""
    from geomprompt.benchmark.compare import KEEP_MIN_AGREEMENT, finish_fast_paths

    assert KEEP_MIN_AGREEMENT == 0.99

    paths = {
        name: {"description": name, "seg_agreement": agree}
        for name, agree in (("eager_fp32", 1.0), ("int8", 0.906), ("ort", 1.0), ("slow", 1.0))
    }
    paths["broken"] = {"description": "could not be built"}
    times = {"fast:eager_fp32": [10.0] * 3, "fast:int8": [6.0] * 3, "fast:ort": [8.0] * 3}
    times["fast:slow"] = [12.0] * 3
    fastest = finish_fast_paths(paths, times)
    assert {n: p["kept"] for n, p in paths.items()} == {
        "eager_fp32": False, "int8": False, "ort": True, "slow": False, "broken": False}  # fmt: skip
    assert paths["int8"]["faster"] and not paths["slow"]["faster"]
    assert fastest["path"] == "ort" and fastest["speedup_vs_eager_fp32"] == pytest.approx(1.25)
    del times["fast:ort"]
    assert finish_fast_paths(paths, times)["path"] == "eager_fp32"  # none kept: the reference


def test_matmul_peak_shrinks_the_product_of_a_slow_kernel(monkeypatch):
    """A kernel at 0.1 GMAC/s (as emulated bf16 runs) is measured on a product of about
    ``target_s``, not on 1024x1024 (10 s a call), and its rate is what it runs at."""
    import time

    import geomprompt.benchmark.roofline as roofline

    sizes = []

    def slow_mm(a, b):
        sizes.append(a.shape[0])
        time.sleep(a.shape[0] ** 3 / 1e8)
        return a

    monkeypatch.setattr(roofline.torch, "mm", slow_mm)
    rate = roofline.matmul_peak(torch.float32, 1, repeats=3, target_s=0.05)
    n = round((1e8 * 0.05) ** (1 / 3))  # 171: a product of 0.05 s at 0.1 GMAC/s
    assert sizes[0] == 128 and abs(sizes[-1] - n) <= 0.1 * n and 1024 not in sizes
    assert 0.07 < rate < 0.1 + 1e-6  # GMAC/s (sleep only overshoots)


def test_input_sizes_per_model():
    s = input_sizes(480, 640)
    assert s["da2_vitb"] == (518, 686) and s["geomprompt"] == (480, 640)
    assert s["geminifusion_mit_b3"] == (480, 640) and s["metric3d_vits"] == (616, 1064)
    s = input_sizes(530, 730)
    assert s["geomprompt"] == (544, 736) and s["geminifusion_mit_b3"] == (480, 672)


def test_tiny_bench_run_json_shape():
    tiny_da2 = {"hidden_size": 64, "heads": 2, "neck": [8, 16, 32, 64], "fusion": 16}
    overrides = {
        "geomprompt": {"kwargs": TINY},
        "geomprompt_recovery": {"kwargs": TINY},
        "da2_vits": {**tiny_da2, "input_side": 70, "hf_id": None},
        "dformer_base": {"model": "dformer_tiny", "kwargs": {"num_classes": 4}},
    }
    keys = ["geomprompt", "geomprompt_fastest", "geomprompt_recovery", "da2_vits", "dformer_base"]
    cfg = BenchConfig(
        models=keys,
        size="64x64",
        runs=2,
        warmup=1,
        fast_paths=["channels_last", "bf16_weights"],
        frame_threads=["none"],  # the whole-frame table: tests/openvino/test_bench_openvino.py
    )
    report = run_bench(cfg, overrides=overrides)
    json.dumps(report)  # JSON-ready
    assert report["device"].startswith("cpu") and set(report["models"]) == set(keys)
    for key in keys:
        m = report["models"][key]
        assert len(m["input_hw"]) == 2 and m["params_m"] > 0
        assert 0 < m["latency_ms"]["median"] <= m["latency_ms"]["p90"]
    for key in ("geomprompt", "da2_vits", "dformer_base"):
        m = report["models"][key]
        assert m["macs_g"] > 0 and m["macs_with_attention_g"] >= m["macs_g"]
        assert m["torch_flops_g"] > 0 and m["peak_mem_mb"] > 0
    assert report["models"]["da2_vits"]["input_hw"] == [70, 70]
    fastest = report["models"]["geomprompt_fastest"]
    assert fastest["path"] in ("eager_fp32", "channels_last", "bf16_weights")
    assert set(report["fast_paths"]) == {"eager_fp32", "channels_last", "bf16_weights"}
    for info in report["fast_paths"].values():
        assert 0.0 <= info["seg_agreement"] <= 1.0 and "kept" in info
        judge = info["by_segmenter"]["dformer_base"]
        assert 0.0 <= judge["control_noise_agreement"] <= 1.0 and judge["max_abs_logit_diff"] >= 0
    assert report["fast_paths"]["eager_fp32"]["max_abs_prompt_diff"] == 0.0
    assert "da2_vits_over_geomprompt" in report["ratios"]
    assert "| model |" in report["markdown"] and "| prompt path |" in report["markdown"]
    assert set(targets(report)) >= {"fastest_2_5x_faster_than_eager_fp32"}
    # bench reports what the measurements mean, not thresholds of ours
    assert "checks" not in report
    summary = report["summary"]
    assert summary["fastest_path"] == fastest["path"]
    assert summary["fastest_speedup_vs_eager_fp32"] == fastest["speedup_vs_eager_fp32"]
    assert summary["da2_vits_over_geomprompt"] == report["ratios"]["da2_vits_over_geomprompt"]
    assert (
        "Fastest path that agrees with eager fp32 (faster and agreeing on >= 99%"
        in (report["markdown"])
    )


def test_bench_cli_writes_json_and_markdown(tmp_path, capsys):
    out = tmp_path / "bench.json"
    args = ["bench", "--models", "geomprompt", "--size", "64x64", "--runs", "1", "--warmup", "0"]
    assert main([*args, "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["models"]["geomprompt"]["input_hw"] == [64, 64]
    assert out.with_suffix(".md").read_text().startswith("Device:")
    assert main(["bench", "--models", "nope", "--out", str(out)]) == 2
    assert "unknown bench model" in capsys.readouterr().err
    assert set(DEFAULT_MODELS) >= {"geomprompt_fastest", "metric3d_vits", "da2_vitb"}


def test_frame_threads_all_means_every_core_even_after_threads(monkeypatch, tmp_path):
    """``--threads 1 --frame-threads 1,all``: ``all`` is the machine's cores, not the thread
    count ``--threads`` just set (a run measured only 1 thread twice that way)."""
    import geomprompt.benchmark.bench as bench
    from geomprompt import runtime

    saved = torch.get_num_threads()
    cores = runtime.cpu_cores()
    torch.set_num_threads(1)
    assert runtime.cpu_cores() == cores >= 1  # not torch's (just changed) thread count
    seen = {}

    def fake_run_bench(cfg, progress=None):
        seen["frame_threads"] = cfg.frame_thread_counts()
        return {"markdown": "Device: fake\n"}

    monkeypatch.setattr(bench, "run_bench", fake_run_bench)
    monkeypatch.setattr(runtime, "cpu_cores", lambda: 7)
    try:
        args = ["bench", "--models", "geomprompt", "--threads", "1", "--frame-threads", "1,all"]
        assert main([*args, "--out", str(tmp_path / "b.json")]) == 0
    finally:
        torch.set_num_threads(saved)
    assert seen["frame_threads"] == [1, 7]


def test_da2_plain_attention_variant_switches_kernel_not_weights():
    from geomprompt.benchmark.rows import build_da2

    tiny = {"hidden_size": 64, "heads": 2, "neck": [8, 16, 32, 64], "fusion": 16, "hf_id": None}
    torch.manual_seed(0)
    sdpa, src = build_da2(tiny, None, torch.device("cpu"))
    torch.manual_seed(0)
    plain, plain_src = build_da2({**tiny, "attention": "eager"}, None, torch.device("cpu"))
    assert plain.backbone.config._attn_implementation == "eager" and "eager" in plain_src
    assert sdpa.backbone.config._attn_implementation == "sdpa" and "eager" not in src
    x = torch.randn(1, 3, 56, 56)
    with torch.no_grad():
        a, b = sdpa(pixel_values=x).predicted_depth, plain(pixel_values=x).predicted_depth
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_dformerv2_is_a_bench_row():
    """DFormerv2-B is a default row and a segmenter the fast paths are judged by."""
    from geomprompt.benchmark.config import BENCH_SEGMENTERS

    assert "dformerv2_base" in DEFAULT_MODELS and "dformerv2_base" in BENCH_SEGMENTERS
    assert input_sizes(480, 640)["dformerv2_base"] == (480, 640)
    tiny = {"model": "dformerv2_tiny", "kwargs": {"num_classes": 4, "decoder_channels": 32}}
    cfg = BenchConfig(models=["dformerv2_base"], size="64x64", runs=1, warmup=0)
    report = run_bench(cfg, overrides={"dformerv2_base": tiny})
    row = report["models"]["dformerv2_base"]
    assert row["label"].startswith("DFormerv2-B") and row["input_hw"] == [64, 64]
    model = create_model("dformerv2_tiny", num_classes=4, decoder_channels=32)
    assert row["params_m"] == pytest.approx(sum(p.numel() for p in model.parameters()) / 1e6)


def test_bench_reports_the_health_check_next_to_geomprompt():
    """``bench`` times routing's per-frame depth health check against its GeomPrompt row."""
    cfg = BenchConfig(models=["geomprompt"], size="64x64", runs=1, warmup=0)
    report = run_bench(cfg, overrides={"geomprompt": {"kwargs": TINY}})
    health = report["health_check"]
    assert health["size"] == [64, 64] and health["health_check_ms"] > 0
    assert health["ratio"] == pytest.approx(
        health["health_check_ms"] / health["geomprompt_ms"], rel=1e-3
    )
    assert "health_check_at_most_5pct_of_geomprompt" in targets(report)
    assert report["summary"]["health_check_share"] == health["ratio"]
    assert "Depth health check" in report["markdown"]
    cfg = BenchConfig(models=["dformer_base"], size="64x64", runs=1, warmup=0)
    tiny = {"dformer_base": {"model": "dformer_tiny", "kwargs": {"num_classes": 4}}}
    assert run_bench(cfg, overrides=tiny)["health_check"] is None

"""benchmarks/gpu_check.py runs in its tiny CPU mode, so the GPU acceptance script cannot rot."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"


def _script():
    spec = importlib.util.spec_from_file_location("gpu_check", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_gpu_check_tiny_mode_passes(tmp_path, monkeypatch):
    # sabotage: tiny parity running the reference execution again (difference exactly 0) failed
    # the `0 <` bound; reporting the requested steps, or `passed` without the CUDA graph error,
    # failed the last lines
    gpu_check = _script()
    out, work = tmp_path / "check", tmp_path / "w"
    assert gpu_check.main(["--tiny", "--out", str(out), "--work", str(work)]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["tiny"] and report["passed"]
    parity = {r["model"]: r for r in report["parity"]}
    assert {"geomprompt_vits16", "dformer_tiny", "geminifusion_mit_b0"} <= set(parity)
    # two executions that differ (float64 vs float32): a difference, inside the bound
    assert all(r["fp32_ok"] and 0 < r["max_abs_diff"] <= r["bound"] for r in parity.values())
    for name in ("geomprompt_vits16", "geomprompt_recovery_vits16"):  # fp16 autocast ran
        assert 0 < parity[name]["fp16_max_abs_diff"] and parity[name]["fp16_ok"], parity[name]
    assert [r["model"] for r in report["latency"]] == [
        "geomprompt",
        "geomprompt_recovery",
        "da2_vits",
        "da2_vitb",
        "dformer_base",
        "geminifusion_mit_b3",
    ]
    assert all(r["eager_ms"] > 0 for r in report["latency"])
    assert report["training"]["steps"] == 3 and report["training"]["images_per_s"] > 0
    assert report["torchrun"]["torchrun_train"]["ok"] and report["torchrun"]["eval"]["ok"]
    assert "| model |" in out.with_suffix(".md").read_text()
    # the steps are read from the trainer state: a loop stopping early is reported as such
    import geomprompt.training.loop as loop

    real = loop.fit
    monkeypatch.setattr(loop, "fit", lambda *a, **k: real(*a, **{**k, "stop_after_steps": 2}))
    short = gpu_check.check_training(gpu_check.torch.device("cpu"), True, work, 3)
    assert (short["steps"], short["steps_requested"]) == (2, 3)
    assert not gpu_check.passed({**report, "training": short})
    graph = [{**report["latency"][0], "cuda_graph_error": "RuntimeError: capture failed"}]
    assert not gpu_check.passed({**report, "latency": graph + report["latency"][1:]})


def test_gpu_check_refuses_cuda_without_a_gpu(capsys, monkeypatch):
    gpu_check = _script()
    monkeypatch.setattr(gpu_check.torch.cuda, "is_available", lambda: False)
    assert gpu_check.main(["--device", "cuda", "--out", "unused"]) == 2
    assert "no CUDA device here" in capsys.readouterr().err

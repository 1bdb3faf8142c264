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


def test_gpu_check_tiny_mode_passes(tmp_path):
    gpu_check = _script()
    out = tmp_path / "check"
    assert gpu_check.main(["--tiny", "--out", str(out), "--work", str(tmp_path / "w")]) == 0
    report = json.loads(out.with_suffix(".json").read_text())
    assert report["tiny"] and report["passed"]
    parity = {r["model"]: r for r in report["parity"]}
    assert {"geomprompt_vits16", "dformer_tiny", "geminifusion_mit_b0"} <= set(parity)
    assert all(r["fp32_ok"] and r["max_abs_diff"] <= r["bound"] for r in parity.values())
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


def test_gpu_check_refuses_cuda_without_a_gpu(capsys, monkeypatch):
    gpu_check = _script()
    monkeypatch.setattr(gpu_check.torch.cuda, "is_available", lambda: False)
    assert gpu_check.main(["--device", "cuda", "--out", "unused"]) == 2
    assert "no CUDA device here" in capsys.readouterr().err

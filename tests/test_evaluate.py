"""End-to-end evaluation: every depth source wired into a tiny frozen segmenter, protocol
defaults, checkpoint checks, the CLI, torchrun (2 gloo processes == 1 process) and the sweep."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from geomprompt.data import EvalTransform, RGBDDataset
from geomprompt.evaluation.depth_sources import DEPTH_SOURCES
from geomprompt.evaluation.evaluate import evaluate
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.models.segmenter import FrozenSegmenter
from helpers import write_tiny_dataset

K = 4
REQUIRED_KEYS = {
    "miou",
    "pixel_accuracy",
    "mean_accuracy",
    "iou_per_class",
    "num_images",
    "depth_source",
    "segmenter",
    "protocol",
    "corruption",
    "severity",
}
TINY_PROMPT = {"encoder": "vit_tiny_patch16_224", "image_size": 64}


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    """A tiny dataset, a tiny DFormer checkpoint and tiny prompt checkpoints for it."""
    root = tmp_path_factory.mktemp("eval")
    data = write_tiny_dataset(root / "data", n_train=2, n_test=3, size=(32, 48), num_classes=K)
    torch.manual_seed(0)
    seg = create_model("dformer_tiny", num_classes=K, decoder_channels=32)
    save_pretrained(seg, root / "seg", task="segmenter")
    out = {"data": data, "seg": root / "seg", "root": root}
    for task, name in (("prompt", "geomprompt_vits16"), ("recovery", "geomprompt_recovery_vits16")):
        module = create_model(name, **TINY_PROMPT)
        method = "recovery" if task == "recovery" else "geomprompt"
        save_pretrained(module, root / task, method=method, segmenter="dformer_tiny")
        out[task] = root / task
    from test_baselines import _tiny_da2, _tiny_onnx

    out["da2"] = _tiny_da2(root / "da2")
    out["da2-metric-indoor"] = _tiny_da2(root / "da2m", "metric")
    out["metric3d"] = _tiny_onnx(root / "m3d.onnx")
    return out


def _segmenter(world) -> FrozenSegmenter:
    from geomprompt.models.official import load_segmenter_model

    return FrozenSegmenter(load_segmenter_model("dformer_tiny", world["seg"]))


def _record(seg: FrozenSegmenter) -> list[torch.Tensor]:
    seen: list[torch.Tensor] = []
    original = seg.forward_native

    def spy(rgb_in, depth_in):
        seen.append(depth_in.detach().clone())
        return original(rgb_in, depth_in)

    seg.forward_native = spy
    return seen


def _options(world, source: str) -> dict:
    opts: dict = {}
    if source in ("broken", "recovery"):
        opts.update(corruption="noise", severity=0.5)
    if source == "geomprompt":
        opts["prompt_checkpoint"] = world["prompt"]
    if source == "recovery":
        opts["recovery_checkpoint"] = world["recovery"]
    if source in ("da2", "da2-metric-indoor", "metric3d"):
        opts["depth_model"] = world[source]
    return opts


@pytest.mark.parametrize("source", sorted(DEPTH_SOURCES))
def test_every_depth_source_reaches_the_segmenter(world, source: str) -> None:
    seg = _segmenter(world)
    seen = _record(seg)
    result = evaluate(
        world["data"],
        seg,
        None,
        source,
        protocol="single",
        max_images=2,
        progress=False,
        **_options(world, source),
    )
    assert REQUIRED_KEYS <= set(result)
    assert result["num_images"] == 2 and result["depth_source"] == source
    assert result["segmenter"] == "dformer_tiny" and result["protocol"] == "single"
    assert 0.0 <= result["miou"] <= 100.0 and set(result["iou_per_class"]) == {
        f"class{k}" for k in range(K)
    }
    json.dumps(result)  # JSON-serialisable as written by the CLI
    # What the segmenter received for image 0 (padded 32x48 -> 32x64), recomputed by hand.
    ds = RGBDDataset(world["data"], "test")
    raw = ds[0]
    depth_in = seen[0]
    assert depth_in.shape == (1, 3, 32, 64)
    if source in ("geomprompt", "recovery"):
        from geomprompt.models.io import load_prompt

        key = "recovery" if source == "recovery" else "prompt"
        module = load_prompt(world[key], source, "dformer_tiny").module
        rgb = EvalTransform("single")(raw)["rgb"][None]
        rgb = torch.nn.functional.pad(rgb, (0, 16))
        if source == "recovery":
            from geomprompt.corruptions import corrupt, eval_rng

            broken = corrupt(raw["depth_u8"], "noise", 0.5, eval_rng(0))
            d = torch.nn.functional.pad(torch.from_numpy(broken).float()[None, None], (0, 16))
            prompt = module.forward_u8(rgb, d)[0]
        else:
            prompt = module(rgb)[0]
        torch.testing.assert_close(depth_in, seg.depth_input_from_prompt(prompt))
        assert result["prompt_variant"] == "full"
    else:
        d = seg.depth_input_from_u8(depth_in.new_zeros(1, 1, 32, 64))
        expected = _expected_depth(source, raw, world)
        d[..., :48] = seg.depth_input_from_u8(torch.from_numpy(expected).float()[None, None])
        torch.testing.assert_close(depth_in, d)


def _expected_depth(source: str, raw: dict, world) -> np.ndarray:
    from geomprompt.baselines.handcrafted import HANDCRAFTED, handcrafted_depth
    from geomprompt.corruptions import corrupt, eval_rng

    if source == "gt":
        return raw["depth_u8"]
    if source == "zeros":
        return np.zeros_like(raw["depth_u8"])
    if source == "broken":
        return corrupt(raw["depth_u8"], "noise", 0.5, eval_rng(0))
    if source in HANDCRAFTED:
        return handcrafted_depth(raw["rgb"], source)
    if source == "metric3d":
        from geomprompt.baselines.metric3d import Metric3DOnnx

        return Metric3DOnnx(world["metric3d"]).depth_u8(raw["rgb"])
    from geomprompt.baselines.depth_anything import DepthAnythingV2

    return DepthAnythingV2(world[source], name=source).depth_u8(raw["rgb"])


@pytest.mark.parametrize("source", ["geomprompt", "recovery"])
def test_depth_view_of_a_prompt_is_its_raw_prediction(world, source: str) -> None:
    from geomprompt.evaluation.depth_sources import build_depth_source

    src = build_depth_source(source, _segmenter(world), **_options(world, source))
    torch.manual_seed(0)
    rgb, depth = torch.randn(1, 3, 32, 48), torch.randint(0, 256, (1, 1, 32, 48)).float()
    view = src.depth_view(rgb, depth)
    from geomprompt.training.tasks import pad_to_multiple

    prompt, rgb_p, depth_p = src.prompt, pad_to_multiple(rgb), pad_to_multiple(depth)
    with torch.no_grad():
        raw = prompt.forward_u8(rgb_p, depth_p)[2] if source == "recovery" else prompt(rgb_p)[2]
    assert view.shape == (1, 1, 32, 48)  # the segmenters' /32 padding is cropped off
    torch.testing.assert_close(view, raw[:, :1, :32, :48])
    assert 0.0 <= float(view.min()) and float(view.max()) <= 255.0


def test_protocol_defaults_and_geminifusion_resizing(world) -> None:
    torch.manual_seed(0)
    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=K, decoder_channels=32))
    r = evaluate(world["data"], seg, depth_source="gt", max_images=1, scales=[1.0], progress=False)
    assert r["protocol"] == "dformer" and r["protocol_settings"] == {"scales": [1.0], "flip": True}
    gf = FrozenSegmenter(create_model("geminifusion_mit_b0", num_classes=K))
    r = evaluate(
        world["data"], gf, depth_source="zeros", short_side=64, max_images=2, progress=False
    )
    assert r["protocol"] == "geminifusion" and r["protocol_settings"]["short_side"] == 64
    # metrics on the resized labels: 32x48 -> 64x96
    ds = RGBDDataset(world["data"], "test")
    labels = [EvalTransform("geminifusion", short_side=64)(ds[i])["label"] for i in range(2)]
    assert labels[0].shape == (64, 96)
    assert r["num_pixels"] == sum(int((lab != 255).sum()) for lab in labels)


def test_prompt_checkpoint_and_argument_checks(world, tmp_path: Path) -> None:
    seg = _segmenter(world)
    wrong = create_model("geomprompt_vits16", **TINY_PROMPT)
    save_pretrained(
        wrong, tmp_path / "gf_prompt", method="geomprompt", segmenter="geminifusion_mit_b3"
    )
    with pytest.raises(ValueError, match="trained for the frozen segmenter geminifusion_mit_b3"):
        evaluate(world["data"], seg, None, "geomprompt", prompt_checkpoint=tmp_path / "gf_prompt")
    with pytest.raises(ValueError, match="--depth-source geomprompt with it"):
        evaluate(
            world["data"],
            seg,
            None,
            "recovery",
            recovery_checkpoint=world["prompt"],
            corruption="noise",
            severity=0.5,
        )
    with pytest.raises(ValueError, match="needs --corruption"):
        evaluate(world["data"], seg, None, "recovery", recovery_checkpoint=world["recovery"])
    with pytest.raises(ValueError, match="--depth-source recovery takes --recovery-checkpoint"):
        evaluate(
            world["data"], seg, None, "recovery", prompt_checkpoint=world["recovery"],
            corruption="noise", severity=0.5,
        )  # fmt: skip
    with pytest.raises(ValueError, match="--depth-source broken"):
        evaluate(world["data"], seg, None, "gt", corruption="noise", severity=0.5)
    with pytest.raises(ValueError, match="needs --prompt-checkpoint"):
        evaluate(world["data"], seg, None, "geomprompt")
    with pytest.raises(ValueError, match="unknown depth source"):
        evaluate(world["data"], seg, None, "sonar")
    with pytest.raises(ValueError, match="segmenter-checkpoint"):
        evaluate(world["data"], "dformer_tiny", None, "gt")


def _cli_env() -> dict[str, str]:
    src = str(Path(__file__).resolve().parents[1] / "src")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": src}
    env.pop("WORLD_SIZE", None)
    return env


def _eval_args(world, out: Path) -> list[str]:
    return [
        "eval", "--data", str(world["data"]), "--segmenter", "dformer_tiny",
        "--segmenter-checkpoint", str(world["seg"]), "--depth-source", "broken",
        "--corruption", "dropout", "--severity", "0.7", "--scales", "0.75,1.0",
        "--workers", "0", "--no-progress", "--out", str(out),
    ]  # fmt: skip


def test_two_gloo_processes_equal_one_process(world, tmp_path: Path) -> None:
    env = _cli_env()
    one, two = tmp_path / "one.json", tmp_path / "two.json"
    cmd = [sys.executable, "-m", "geomprompt", *_eval_args(world, one)]
    subprocess.run(cmd, env=env, check=True, timeout=120, capture_output=True)
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
        "-m", "geomprompt", *_eval_args(world, two),
    ]  # fmt: skip
    proc = subprocess.run(cmd, env=env, timeout=180, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    a, b = json.loads(one.read_text()), json.loads(two.read_text())
    assert a["world_size"] == 1 and b["world_size"] == 2
    assert a["num_images"] == b["num_images"] == 3  # 3 images over 2 ranks: none twice
    assert a["confusion_matrix"] == b["confusion_matrix"]
    assert a["miou"] == b["miou"] and a["pixel_accuracy"] == b["pixel_accuracy"]
    ds = RGBDDataset(world["data"], "test")
    assert b["num_pixels"] == sum(int((ds[i]["label"] != 255).sum()) for i in range(3))


def test_cli_eval_writes_the_result_and_examples(world, tmp_path: Path, capsys) -> None:
    from geomprompt.cli import main

    out = tmp_path / "res.json"
    args = _eval_args(world, out)
    args[args.index("broken")] = "recovery"
    args += ["--recovery-checkpoint", str(world["recovery"]), "--protocol", "single"]
    args += ["--examples", "2", "--label", "tiny"]
    args.remove("--scales")
    args.remove("0.75,1.0")
    assert main(args) == 0
    r = json.loads(out.read_text())
    assert REQUIRED_KEYS <= set(r) and r["label"] == "tiny"
    import yaml

    written = yaml.safe_load(out.with_suffix(".config.yaml").read_text())
    assert written["depth_source"] == "recovery" and written["out"] == str(out)
    assert written["recovery_checkpoint"] == str(world["recovery"]) and written["seed"] == 0
    assert (r["corruption"], r["severity"]) == ("dropout", 0.7)
    assert "miou_present" in r and "all classes" in r["miou_convention"]
    from geomprompt.reports.figures import load_examples

    ex = load_examples(r["examples_file"])
    assert len(ex) == 2 and ex[0]["rgb"].shape == (32, 48, 3)
    assert ex[0]["prediction"].shape == ex[0]["label"].shape == ex[0]["depth_view"].shape
    assert "mIoU" in capsys.readouterr().out
    bad = _eval_args(world, tmp_path / "other.json")  # not the result above: eval keeps it
    bad[bad.index("broken")] = "geomprompt"
    del bad[bad.index("--corruption") : bad.index("--corruption") + 4]
    assert main(bad) == 2  # user error, printed without a traceback
    assert "prompt-checkpoint" in capsys.readouterr().err


def test_sweep_is_resumable(world, tmp_path: Path, monkeypatch) -> None:
    from geomprompt.evaluation import sweep as sweep_mod

    kwargs = dict(
        corruptions=["quantize", "noise"], severities=[0.9], references=["gt"],
        protocol="single", max_images=1, progress=False,
    )  # fmt: skip
    rows = sweep_mod.run_sweep(
        world["data"], "dformer_tiny", world["seg"], world["recovery"], tmp_path, **kwargs
    )
    assert len(rows) == 1 + 2 * 1 * 2
    assert len(list((tmp_path / "cells").glob("*.json"))) == 5
    lines = (tmp_path / "sweep.csv").read_text().strip().splitlines()
    assert lines[0].startswith("depth_source,corruption,severity,miou") and len(lines) == 6
    assert not (tmp_path / "robustness.png").exists()  # evaluation computes; reports draw
    (tmp_path / "cells" / "recovery__noise__0.90.json").unlink()
    calls = []

    def counting(*a, **k):
        calls.append(k.get("depth_source", a[3] if len(a) > 3 else None))
        return real(*a, **k)

    real = sweep_mod.evaluate
    monkeypatch.setattr(sweep_mod, "evaluate", counting)
    again = sweep_mod.run_sweep(
        world["data"], "dformer_tiny", world["seg"], world["recovery"], tmp_path, **kwargs
    )
    assert len(calls) == 1  # only the deleted cell is recomputed
    before = {(r["depth_source"], r["corruption"], r["severity"]): r["miou"] for r in rows}
    after = {(r["depth_source"], r["corruption"], r["severity"]): r["miou"] for r in again}
    assert before == after  # and it reproduces exactly (seeded per image)
    # the command: same cells (all cached now), plus the figure and the resolved config
    from geomprompt.cli import main

    calls.clear()
    argv = ["sweep", "--data", str(world["data"]), "--segmenter", "dformer_tiny"]
    argv += ["--segmenter-checkpoint", str(world["seg"]), "--recovery-checkpoint"]
    argv += [str(world["recovery"]), "--corruptions", "quantize,noise", "--severities", "0.9"]
    argv += ["--references", "gt", "--protocol", "single", "--max-images", "1", "--out"]
    argv += [str(tmp_path), "--no-progress", "--workers", "0"]
    assert main(argv) == 0 and calls == []
    assert (tmp_path / "robustness.png").stat().st_size > 0
    assert (tmp_path / "config.yaml").is_file()

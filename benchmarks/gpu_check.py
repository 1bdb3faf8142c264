"""GPU acceptance check of geomprompt: one script, one JSON and one Markdown table, <= 8 minutes.

Run on a machine with an NVIDIA GPU, from a checkout with the package installed:

    python benchmarks/gpu_check.py --out gpu_check            # writes gpu_check.json / .md

It checks, on ``--device`` (default ``cuda``):

1. parity: every registered model's CUDA output against the CPU fp32 output of the same weights
   (TF32 off; ``max|cuda - cpu| <= 1e-4 + 1e-4 * max|cpu|``), and under fp16 autocast the argmax
   agreement of the segmenters (>= 99.9%) and the prompt modules' error (<= 1% of their range).
   DFormer's random NMF bases are fixed (the export wrapper's seeded bases), since CPU and CUDA
   draw different random numbers. ``--tiny`` on the CPU compares two executions that differ as
   well: float64 against float32, and fp16 autocast on the CPU;
2. latency, fp16 autocast, CUDA events, batch 1 at 480x640: GeomPrompt, Recovery, DA2 ViT-S/B,
   DFormer-Base, GeminiFusion MiT-B3, eager, captured in a CUDA graph, and ``torch.compile``
   (``mode="reduce-overhead"``: inductor + CUDA graphs) for the prompt modules;
3. training: 50 optimizer steps (the steps reported are those the saved trainer state records) of the paper's recipe (``geomprompt.training.fit``: OHEM + TV +
   L1, AdamW, clipping, EMA) for GeomPrompt against a frozen DFormer-Base at 480x480, batch 8,
   fp16 with GradScaler: peak memory and images/s;
4. a one-GPU ``torchrun`` training and evaluation smoke (``geomprompt train``, ``geomprompt eval``).

``--tiny`` runs the same code on tiny models, small images and the CPU in well under a minute: CI
runs it (tests/test_gpu_check.py) so that the script cannot rot. Models are random (latency and
parity do not depend on the weights); nothing is downloaded.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import torch

TINY_PROMPT = {"encoder": "vit_tiny_patch16_224", "image_size": 64, "residual_scale": 80.0}
TINY_DA2 = {"hidden_size": 64, "heads": 2, "neck": [8, 16, 32, 64], "fusion": 16, "hf_id": None}


# ------------------------------------------------------------------------------------ parity
def _model_inputs(name: str, model: torch.nn.Module, hw: tuple[int, int], gen: torch.Generator):
    h, w = hw
    rgb = torch.randn((1, 3, h, w), generator=gen)
    if getattr(model, "family", None) == "geomprompt":
        if model.is_recovery:
            return [rgb, model.normalise_depth(torch.rand((1, 1, h, w), generator=gen) * 255)]
        return [rgb]
    return [rgb, torch.randn((1, 3, h, w), generator=gen)]


def _runnable(name: str, model: torch.nn.Module) -> torch.nn.Module:
    """The model as ``f(*inputs) -> Tensor``: prompt modules give the prompt; segmenters run
    through the frozen wrapper with DFormer's NMF bases fixed."""
    from geomprompt.export.onnx import SegmentOnnxModel
    from geomprompt.models.segmenter import FrozenSegmenter

    if getattr(model, "family", None) == "geomprompt":

        class _Prompt(torch.nn.Module):
            def __init__(self, m):
                super().__init__()
                self.m = m

            def forward(self, *x):
                return self.m(*x)[0]

        return _Prompt(model).eval()
    return SegmentOnnxModel(None, FrozenSegmenter(model), seed=0).eval()


def _other_run(f: torch.nn.Module, inputs: list[torch.Tensor], device: torch.device):
    """``(output, low-precision output)`` of ``f`` executed another way than the CPU fp32
    reference: on ``device`` in fp32 and under fp16 autocast; on the CPU (``--tiny``) in float64
    and under fp16 autocast (emulated), so that the comparison is never of one execution with
    itself."""
    if device.type == "cpu":
        with torch.autocast("cpu", dtype=torch.float16):
            half = f(*inputs).float()
        out = f.double()(*[x.double() for x in inputs]).float()
        f.float()
        return out, half
    f.to(device)
    on = [x.to(device) for x in inputs]
    out = f(*on).float().cpu()
    with torch.autocast(device.type, dtype=torch.float16):
        half = f(*on).float().cpu()
    f.cpu()
    return out, half


def check_parity(device: torch.device, tiny: bool, hw: tuple[int, int]) -> list[dict[str, Any]]:
    from geomprompt.models import create_model, list_models

    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    names = list_models()
    if tiny:
        names = [n for n in names if n in ("geomprompt_vits16", "geomprompt_recovery_vits16")]
        names += ["dformer_tiny", "geminifusion_mit_b0"]
    rows = []
    for name in names:
        kwargs = TINY_PROMPT if tiny and name.startswith("geomprompt") else {}
        if not name.startswith("geomprompt"):
            kwargs = {"num_classes": 4 if tiny else 37}
        torch.manual_seed(0)
        row: dict[str, Any] = {"model": name}
        try:
            model = create_model(name, **kwargs).eval()
            if getattr(model, "family", None) == "geomprompt":
                with torch.no_grad():  # zero-initialised layers would hide half the model
                    for p in model.parameters():
                        if not p.any():
                            p.normal_(0, 0.05)
            f = _runnable(name, model)
            inputs = _model_inputs(name, model, hw, torch.Generator().manual_seed(1))
            with torch.inference_mode():
                ref = f(*inputs).float()
                out, half = _other_run(f, inputs, device)
            diff = float((out - ref).abs().max())
            bound = 1e-4 + 1e-4 * float(ref.abs().max())
            row.update(max_abs_diff=diff, bound=bound, fp32_ok=diff <= bound)
            if ref.shape[1] == 3 and getattr(model, "family", None) == "geomprompt":
                err = float((half - ref).abs().max())
                row.update(
                    fp16_max_abs_diff=err, fp16_ok=err <= 0.01 * float(ref.abs().max()) + 0.01
                )
            else:
                agree = float((half.argmax(1) == ref.argmax(1)).float().mean())
                row.update(fp16_agreement=agree, fp16_ok=agree >= 0.999)
        except Exception as err:  # report and go on: one broken model must not hide the others
            row.update(
                error=f"{type(err).__name__}: {str(err)[:200]}", fp32_ok=False, fp16_ok=False
            )
        if device.type == "cuda":
            torch.cuda.empty_cache()
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------------- latency
def _time(fn, device: torch.device, runs: int, warmup: int) -> float:
    from geomprompt.benchmark.timing import latency_stats, time_interleaved

    return latency_stats(time_interleaved({"f": fn}, runs, warmup, device)["f"])["median"]


def _graphed(fn, device: torch.device):
    """``fn`` captured once in a CUDA graph (replayed per call)."""
    stream = torch.cuda.Stream(device)
    stream.wait_stream(torch.cuda.current_stream(device))
    with torch.cuda.stream(stream):
        for _ in range(3):
            fn()
    torch.cuda.current_stream(device).wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        fn()
    return graph.replay


def check_latency(device: torch.device, tiny: bool, hw: tuple[int, int], runs: int):
    from geomprompt.benchmark.rows import (
        DEFAULT_SPECS,
        build_da2,
        build_prompt,
        build_segmenter,
        input_sizes,
    )
    from geomprompt.extras import missing_of

    sizes = input_sizes(*hw, da2_side=70 if tiny else 518, gf_short_side=hw[0])
    rows = []
    keys = ["geomprompt", "geomprompt_recovery", "da2_vits", "da2_vitb", "dformer_base",
            "geminifusion_mit_b3"]  # fmt: skip
    for key in keys:
        spec = dict(DEFAULT_SPECS[key])
        if tiny:
            spec = {
                "geomprompt": {**spec, "kwargs": TINY_PROMPT},
                "geomprompt_recovery": {**spec, "kwargs": TINY_PROMPT},
                "da2_vits": {**spec, **TINY_DA2},
                "da2_vitb": {**spec, **TINY_DA2},
                "dformer_base": {"model": "dformer_tiny", "kwargs": {"num_classes": 4}},
                "geminifusion_mit_b3": {
                    "model": "geminifusion_mit_b0",
                    "kwargs": {"num_classes": 4},
                },
            }[key]
        h, w = sizes[key]
        torch.manual_seed(0)
        gen = torch.Generator().manual_seed(0)
        row: dict[str, Any] = {"model": key, "input_hw": [h, w]}
        missing = (
            missing_of(["transformers"], "Depth Anything V2") if key.startswith("da2") else None
        )
        if missing is not None:  # an extra not installed: said once, not a failed row
            print(f"gpu_check: skipping {key}: {missing}", file=sys.stderr)
            rows.append({**row, "skipped": missing})
            continue
        m = None
        try:
            if key.startswith("geomprompt"):
                m, _ = build_prompt(spec, None, device)
                x = [t.to(device) for t in _model_inputs(key, m, (h, w), gen)]
                call = lambda m=m, x=x: m(*x)  # noqa: E731
            elif key.startswith("da2"):
                m, _ = build_da2(spec, None, device)
                x = torch.randn((1, 3, h, w), generator=gen).to(device)
                call = lambda m=m, x=x: m(pixel_values=x).predicted_depth  # noqa: E731
            else:
                m, _ = build_segmenter(spec, None, device)
                x = [torch.randn((1, 3, h, w), generator=gen).to(device) for _ in range(2)]
                call = lambda m=m, x=x: m(*x)  # noqa: E731

            def fp16(call=call):
                with torch.autocast(
                    device.type, dtype=torch.float16, enabled=device.type == "cuda"
                ):
                    return call()

            with torch.inference_mode():
                row["eager_ms"] = _time(fp16, device, runs, 2)
                if device.type == "cuda":
                    try:
                        row["cuda_graph_ms"] = _time(_graphed(fp16, device), device, runs, 2)
                    except Exception as err:
                        row["cuda_graph_error"] = f"{type(err).__name__}: {str(err)[:160]}"
            if key.startswith("geomprompt") and device.type == "cuda":
                compiled = torch.compile(m, mode="reduce-overhead")

                def comp(compiled=compiled, x=x):
                    with torch.autocast("cuda", dtype=torch.float16):
                        return compiled(*x)

                with torch.inference_mode():
                    row["compile_cuda_graphs_ms"] = _time(comp, device, runs, 3)
        except Exception as err:
            row["error"] = f"{type(err).__name__}: {str(err)[:200]}"
        rows.append(row)
        del m
        if device.type == "cuda":
            torch.cuda.empty_cache()
    return rows


# ---------------------------------------------------------------------------------- training
def _dataset(root: Path, n: int, size: tuple[int, int]) -> Path:
    from geomprompt.data.synth import generate_dataset

    if not (root / "train.txt").is_file():
        generate_dataset(str(root), n_train=n, n_test=max(4, n // 8), size=size, seed=0,
                         workers=os.cpu_count() or 1)  # fmt: skip
    return root


def _random_segmenter(root: Path, name: str, num_classes: int) -> Path:
    from geomprompt.models import create_model
    from geomprompt.models.io import save_pretrained

    out = root / f"seg_{name}"
    if not out.exists():
        torch.manual_seed(0)
        save_pretrained(create_model(name, num_classes=num_classes), out)
    return out


def check_training(device: torch.device, tiny: bool, work: Path, steps: int) -> dict[str, Any]:
    """``steps`` optimizer steps of the recipe through :func:`geomprompt.training.fit`."""
    from geomprompt.data.synth import SYNTH_CLASSES
    from geomprompt.training.config import PromptTrainConfig
    from geomprompt.training.loop import TrainingError, fit
    from geomprompt.training.tasks import PromptTask

    size, crop, batch = ((64, 64), "64x64", 2) if tiny else ((480, 640), "480x480", 8)
    data = _dataset(work / ("tiny" if tiny else "full"), max(8, steps * batch // 4), size)
    seg_name = "dformer_tiny" if tiny else "dformer_base"
    seg = _random_segmenter(work, seg_name, len(SYNTH_CLASSES))
    cfg = PromptTrainConfig(
        data=str(data), segmenter=seg_name, segmenter_checkpoint=str(seg), method="geomprompt",
        out=str(work / f"train_{seg_name}"), epochs=1000, batch_size=batch, effective_batch=batch,
        crop=crop, device=str(device), precision="fp16" if device.type == "cuda" else "fp32",
        workers=2, val_every=10**6, checkpoint_every=10**6,
        **({"encoder": "vit_tiny_patch16_224", "image_size": 64} if tiny else {}),
    )  # fmt: skip
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    try:
        fit(PromptTask(), cfg, force=True, stop_after_steps=steps)
    except TrainingError as err:  # stop_after_steps stops the loop as if it were killed
        if "stopped after" not in str(err):
            raise
    seconds = time.perf_counter() - t0
    from geomprompt.training.checkpoint import load_last

    done = int(load_last(Path(cfg.out))[3]["step"])  # what ran, as the trainer saved it
    out = {"steps": done, "steps_requested": steps, "batch": batch, "crop": crop}
    out["seconds"] = seconds
    out["images_per_s"] = done * batch / seconds
    out["precision"] = cfg.precision
    if device.type == "cuda":
        out["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
    return out


def check_torchrun(device: torch.device, work: Path) -> dict[str, Any]:
    """One-process ``torchrun`` training then evaluation on tiny data (``geomprompt train``)."""
    from geomprompt.data.synth import SYNTH_CLASSES

    data = _dataset(work / "smoke", 8, (64, 64))
    seg = _random_segmenter(work, "dformer_tiny", len(SYNTH_CLASSES))
    run = work / "smoke_run"
    dev = "cuda" if device.type == "cuda" else "cpu"
    train = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=1",
             "-m", "geomprompt", "train", "--data", str(data), "--segmenter", "dformer_tiny",
             "--segmenter-checkpoint", str(seg), "--method", "geomprompt", "--encoder",
             "vit_tiny_patch16_224", "--image-size", "64", "--crop", "64x64", "--epochs", "1",
             "--batch-size", "2", "--effective-batch", "2", "--workers", "0", "--device", dev,
             "--out", str(run), "--force"]  # fmt: skip
    evaluate = [sys.executable, "-m", "geomprompt", "eval", "--data", str(data), "--segmenter",
                "dformer_tiny", "--segmenter-checkpoint", str(seg), "--depth-source",
                "geomprompt", "--prompt-checkpoint", str(run), "--protocol", "single",
                "--max-images", "2", "--workers", "0", "--device", dev, "--no-progress",
                "--out", str(work / "smoke_eval.json")]  # fmt: skip
    out: dict[str, Any] = {}
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for name, cmd in (("torchrun_train", train), ("eval", evaluate)):
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
        out[name] = {"ok": proc.returncode == 0, "seconds": time.perf_counter() - t0}
        if proc.returncode != 0:
            out[name]["stderr_tail"] = proc.stderr[-1500:]
            break
    if out.get("eval", {}).get("ok"):
        result = json.loads((work / "smoke_eval.json").read_text())
        out["eval"]["miou"] = result.get("metrics", result).get("miou")
    return out


# ------------------------------------------------------------------------------------ report
def markdown(report: dict[str, Any]) -> str:
    def f(v: Any, spec: str = ".2f") -> str:
        return "-" if v is None else format(v, spec)

    lines = [f"GPU check on {report['device']} ({'tiny CPU mode' if report['tiny'] else 'full'}), "
             f"torch {report['torch']}; {report['seconds']:.0f} s; passed: {report['passed']}.",
             "", "| model | max abs diff vs CPU fp32 | bound | fp32 ok | fp16 agreement / diff | "
             "fp16 ok |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in report["parity"]:
        fp16 = r.get("fp16_agreement", r.get("fp16_max_abs_diff"))
        lines.append(
            f"| {r['model']} | {f(r.get('max_abs_diff'), '.2e')} | {f(r.get('bound'), '.2e')} | "
            f"{r['fp32_ok']} | {f(fp16, '.5f')} | {r['fp16_ok']}{' ' + r['error'] if 'error' in r else ''} |"
        )
    lines += ["", "| model (fp16) | input | eager (ms) | CUDA graph (ms) | compile + CUDA graphs (ms) |",
              "|---|---|---|---|---|"]  # fmt: skip
    for r in report["latency"]:
        lines.append(
            f"| {r['model']} | {r['input_hw'][0]}x{r['input_hw'][1]} | {f(r.get('eager_ms'))} | "
            f"{f(r.get('cuda_graph_ms'))} | {f(r.get('compile_cuda_graphs_ms'))} |"
            + (f" {r['error']}" if "error" in r else "")
            + (f" skipped: {r['skipped']}" if "skipped" in r else "")
        )
    t = report["training"]
    lines += ["", f"Training: {t.get('steps')} steps, batch {t.get('batch')}, crop {t.get('crop')}, "
              f"{t.get('precision')}: {f(t.get('images_per_s'))} images/s, peak memory "
              f"{f(t.get('peak_memory_gb'))} GB." + (f" {t['error']}" if "error" in t else "")]  # fmt: skip
    s = report["torchrun"]
    lines.append(f"torchrun smoke: {json.dumps(s)[:600]}")
    return "\n".join(lines) + "\n"


def passed(report: dict[str, Any]) -> bool:
    """Every parity row within its bounds, every latency row measured (a CUDA graph that could
    not be captured fails it too; a row whose extra is not installed is skipped, not failed),
    the training ran the steps asked for, the smoke runs ok."""
    t = report["training"]
    return (
        all(r["fp32_ok"] and r["fp16_ok"] for r in report["parity"])
        and all("error" not in r and "cuda_graph_error" not in r for r in report["latency"])
        and any("eager_ms" in r for r in report["latency"])
        and "error" not in t
        and t.get("steps") == t.get("steps_requested")
        and all(v.get("ok") for v in report["torchrun"].values())
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="gpu_check", help="writes OUT.json and OUT.md")
    p.add_argument("--device", default="cuda", help="cuda, cuda:N (cpu with --tiny)")
    p.add_argument("--tiny", action="store_true", help="tiny models on the CPU (CI)")
    p.add_argument("--runs", type=int, default=20, help="timed runs per latency row")
    p.add_argument("--steps", type=int, default=50, help="optimizer steps of the training check")
    p.add_argument("--work", default=None, help="scratch folder (default: a temporary one)")
    args = p.parse_args(argv)
    device = torch.device("cpu" if args.tiny and args.device == "cuda" else args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        print(
            "gpu_check: no CUDA device here; run it on a GPU machine, or pass --tiny",
            file=sys.stderr,
        )
        return 2
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as tmp:
        work = Path(args.work or tmp)
        work.mkdir(parents=True, exist_ok=True)
        steps = min(args.steps, 3) if args.tiny else args.steps
        report: dict[str, Any] = {
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
            "tiny": args.tiny,
            "torch": torch.__version__,
            "parity": check_parity(device, args.tiny, (64, 96) if args.tiny else (256, 320)),
            "latency": check_latency(
                device,
                args.tiny,
                (64, 64) if args.tiny else (480, 640),
                2 if args.tiny else args.runs,
            ),  # fmt: skip
        }
        try:
            report["training"] = check_training(device, args.tiny, work, steps)
        except Exception as err:
            report["training"] = {"error": f"{type(err).__name__}: {str(err)[:300]}"}
        report["torchrun"] = check_torchrun(device, work)
    report["seconds"] = time.perf_counter() - t0
    report["passed"] = passed(report)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(report, indent=2))
    text = markdown(report)
    out.with_suffix(".md").write_text(text)
    print(text)
    return 0 if report["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())

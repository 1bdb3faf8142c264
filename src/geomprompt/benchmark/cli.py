"""``geomprompt bench``: the efficiency table of the GeomPrompt paper, measured on this machine."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

_KEYS = (
    "geomprompt,geomprompt_fastest,geomprompt_recovery,da2_vits,da2_vitb,da2_vitb_plain_attn,"
    "metric3d_vits,dformer_base,geminifusion_mit_b3"
)


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto (default: cpu)")
    p.add_argument("--size", default="480x640", help="camera frame HxW (default 480x640)")
    p.add_argument(
        "--dtype",
        default="fp32",
        choices=("fp32", "fp16", "bf16"),
        help="precision of every PyTorch model: eager fp32, or fp16/bf16 autocast",
    )
    p.add_argument("--output", required=True, help="JSON report; the Markdown table goes beside")
    p.add_argument("--models", default=_KEYS, help=f"comma-separated subset of {_KEYS}")
    p.add_argument("--runs", type=int, default=20, help="timed runs per model (default 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed runs first (default 3)")
    p.add_argument(
        "--fast-paths",
        default="",
        help="comma-separated prompt paths to try (default: all for the device; see "
        "geomprompt.benchmark.fast.FAST_PATHS)",
    )
    p.add_argument(
        "--no-compile", action="store_true", help="skip the torch.compile paths (slow to build)"
    )
    p.add_argument("--prompt-checkpoint", help="GeomPrompt checkpoint (default: random weights)")
    p.add_argument("--recovery-checkpoint", help="GeomPrompt-Recovery checkpoint")
    p.add_argument("--dformer-checkpoint", help="DFormer-Base weights (official .pth or ours)")
    p.add_argument("--geminifusion-checkpoint", help="GeminiFusion MiT-B3 weights")
    p.add_argument("--da2-small", help="local transformers folder of Depth-Anything-V2-Small-hf")
    p.add_argument("--da2-base", help="local transformers folder of Depth-Anything-V2-Base-hf")
    p.add_argument("--metric3d-onnx", help="Metric3Dv2 ViT-S ONNX file (metric3d_vits needs it)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")


def _run(args: argparse.Namespace) -> int:
    import torch

    from geomprompt.benchmark.bench import run_bench
    from geomprompt.utils import atomic_write, parse_hw, write_json

    if args.runs < 1 or args.warmup < 0:
        raise ValueError("--runs must be >= 1 and --warmup >= 0")
    if args.threads:
        torch.set_num_threads(args.threads)
    checkpoints = {
        "geomprompt": args.prompt_checkpoint,
        "geomprompt_recovery": args.recovery_checkpoint,
        "dformer_base": args.dformer_checkpoint,
        "geminifusion_mit_b3": args.geminifusion_checkpoint,
        "da2_vits": args.da2_small,
        "da2_vitb": args.da2_base,
        "da2_vitb_plain_attn": args.da2_base,
    }
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    fast = [f.strip() for f in args.fast_paths.split(",") if f.strip()] or None
    report = run_bench(
        models=models,
        size=parse_hw(args.size),
        device=args.device,
        dtype=args.dtype,
        runs=args.runs,
        warmup=args.warmup,
        fast_paths=fast,
        compile=not args.no_compile,
        checkpoints={k: v for k, v in checkpoints.items() if v},
        metric3d_onnx=args.metric3d_onnx,
        progress=lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True),
    )
    out = Path(args.output)
    write_json(out, report)
    md = out.with_suffix(".md")
    atomic_write(md, lambda p: p.write_text(report["markdown"]))
    print(report["markdown"])
    for name, ok in report["checks"].items():
        print(f"{name}: {'yes' if ok else 'NO'}")
    print(f"wrote {out} and {md}")
    return 0


COMMANDS = {"bench": ("efficiency benchmark: params, MACs, latency, memory", _add, _run)}

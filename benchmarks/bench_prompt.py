"""GeomPrompt's prompt module against Depth Anything V2 ViT-B, with every fast path.

A focused run of ``geomprompt bench`` (the must-show of the efficiency issue): GeomPrompt eager
fp32 vs DA2 ViT-B eager fp32 at the same camera frame, and the prompt's fast paths (bf16,
channels-last, torch.compile, onnxruntime; fp16 on GPU) with their prompt differences and
segmentation agreement through DFormer-Base. Weights are random unless checkpoints are given
(latency does not depend on them).

    python benchmarks/bench_prompt.py --size 480x640 --runs 20 --output bench_prompt.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from geomprompt.benchmark.bench import run_bench
from geomprompt.utils import atomic_write, parse_hw, write_json


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cpu")
    p.add_argument("--size", default="480x640")
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--no-compile", action="store_true", help="skip the torch.compile paths")
    p.add_argument("--no-da2", action="store_true", help="only the prompt's fast paths")
    p.add_argument("--prompt-checkpoint", help="GeomPrompt checkpoint (default: random weights)")
    p.add_argument("--dformer-checkpoint", help="DFormer-Base weights for the agreement check")
    p.add_argument("--output", default="bench_prompt.json")
    args = p.parse_args(argv)
    models = ["geomprompt", "geomprompt_fastest"] + ([] if args.no_da2 else ["da2_vitb"])
    checkpoints = {"geomprompt": args.prompt_checkpoint, "dformer_base": args.dformer_checkpoint}
    report = run_bench(
        models=models,
        size=parse_hw(args.size),
        device=args.device,
        runs=args.runs,
        warmup=args.warmup,
        compile=not args.no_compile,
        checkpoints={k: v for k, v in checkpoints.items() if v},
        progress=lambda msg: print(f"[bench_prompt] {msg}", file=sys.stderr, flush=True),
    )
    out = Path(args.output)
    write_json(out, report)
    atomic_write(out.with_suffix(".md"), lambda f: f.write_text(report["markdown"]))
    print(report["markdown"])
    print({k: round(v, 2) for k, v in report["ratios"].items()})
    print(report["checks"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

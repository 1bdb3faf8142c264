"""The per-frame depth-health check against GeomPrompt's latency: what routing adds per frame.

Times the health check (the statistics and the learned head of a router, or the default rules)
and GeomPrompt, interleaved, batch 1, fp32 eager, at one frame size, and prints their medians
and ratio (:func:`geomprompt.evaluation.routed.latency.health_latency`). GeomPrompt is the paper's ViT-S/16
with random weights unless ``--prompt-checkpoint`` is given (latency does not depend on them).

    python benchmarks/bench_health.py --size 480x640 --router runs/router --out bench_health.json
"""

from __future__ import annotations

import argparse
import json
import sys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", default="480x640", help="frame size HxW (default: 480x640)")
    p.add_argument("--router", help="router folder or router.json (default: the default rules)")
    p.add_argument("--prompt-checkpoint", help="a GeomPrompt checkpoint (default: ViT-S/16)")
    p.add_argument("--runs", type=int, default=10, help="timed repetitions (default: 10)")
    p.add_argument("--device", default="cpu", help="where GeomPrompt runs (default: cpu)")
    p.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    p.add_argument("--out", help="also write the result as JSON here")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    import torch

    from geomprompt.evaluation.routed.latency import health_latency
    from geomprompt.utils import parse_hw

    if args.threads:
        torch.set_num_threads(args.threads)
    prompt = None
    if args.prompt_checkpoint:
        from geomprompt.models.io import load_prompt

        prompt = load_prompt(args.prompt_checkpoint, "geomprompt").module
    result = health_latency(
        parse_hw(args.size), prompt=prompt, router=args.router, runs=args.runs, device=args.device
    )
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

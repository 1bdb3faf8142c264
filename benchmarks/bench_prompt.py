"""GeomPrompt's prompt module against Depth Anything V2 ViT-B, with every fast path.

A focused run of ``geomprompt bench``: GeomPrompt eager
fp32 vs DA2 ViT-B eager fp32 at the same camera frame, and the prompt's fast paths (bf16,
channels-last, torch.compile, onnxruntime; fp16 on GPU) with their prompt differences and
segmentation agreement through DFormer-Base. Weights are random unless checkpoints are given
(latency does not depend on them). Every ``geomprompt bench`` flag works here; ``--no-da2``
drops the DA2 row.

    python benchmarks/bench_prompt.py --device cpu --size 480x640 --runs 20 --out bench_prompt.json
"""

from __future__ import annotations

import sys

from geomprompt.cli import main as geomprompt_main


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    models = ["geomprompt", "geomprompt_fastest", "da2_vitb"]
    if "--no-da2" in argv:
        argv.remove("--no-da2")
        models.remove("da2_vitb")
    if not any(a == "--out" or a.startswith("--out=") for a in argv):
        argv += ["--out", "bench_prompt.json"]
    return geomprompt_main(["bench", "--models", ",".join(models), *argv])


if __name__ == "__main__":
    raise SystemExit(main())

"""``geomprompt bench``: the efficiency table of the GeomPrompt paper, measured on this machine.

Flags come from :class:`~geomprompt.benchmark.config.BenchConfig`; the report is written as JSON
with its Markdown table and the resolved ``<out>.config.yaml`` beside it.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from geomprompt.benchmark.config import BENCH_SEGMENTERS, BenchConfig
from geomprompt.config import add_config_arguments, config_from_args, write_config

__all__ = ["BENCH_SEGMENTERS", "COMMANDS", "run_bench_config"]


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, BenchConfig)


def run_bench_config(cfg: BenchConfig) -> dict:
    """Measure as ``cfg`` says; writes ``cfg.out`` (JSON), its ``.md`` table and
    ``.config.yaml``; returns the report."""
    import torch

    from geomprompt import checks
    from geomprompt.benchmark.bench import run_bench
    from geomprompt.config import check_config
    from geomprompt.utils import atomic_write, write_json

    check_config(cfg)
    checks.output_file("--out", cfg.out, "bench.json")
    checks.checkpoints_in_use(cfg, "bench")
    if cfg.judge:  # a missing or unfinished judge is said before any long work
        from geomprompt.benchmark.judge import load_judge

        load_judge(cfg.judge, max_images=1)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    report = run_bench(
        cfg, progress=lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True)
    )
    out = Path(cfg.out)
    write_json(out, report)
    md = out.with_suffix(".md")
    atomic_write(md, lambda p: p.write_text(report["markdown"]))
    write_config(cfg, out.with_suffix(".config.yaml"))
    print(report["markdown"])
    print(f"wrote {out} and {md}")
    return report


def _run(args: argparse.Namespace) -> int:
    run_bench_config(config_from_args(args, BenchConfig))
    return 0


COMMANDS = {"bench": ("efficiency benchmark: params, MACs, latency, memory", _add, _run)}

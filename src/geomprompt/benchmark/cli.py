"""``geomprompt bench``: the efficiency table of the GeomPrompt paper, measured on this machine."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

from geomprompt.benchmark import DEFAULT_MODELS
from geomprompt.config import (
    Alias,
    add_config_arguments,
    config_from_args,
    device_field,
    option,
    out_field,
    precision_field,
    prompt_checkpoint_field,
    recovery_checkpoint_field,
    seed_field,
    segmenter_checkpoint_field,
    segmenter_field,
    write_config,
)

#: The segmenters of the efficiency table (random weights unless a checkpoint is given).
BENCH_SEGMENTERS = ("dformer_base", "geminifusion_mit_b3", "dformerv2_base")


def _segmenter_alias(flag: str, name: str) -> Alias:
    return Alias(
        flag, note=f"--segmenter {name} --segmenter-checkpoint FILE", also=(("segmenter", name),)
    )


@dataclass
class BenchConfig:
    """``geomprompt bench``: parameters, multiply-adds and latency against the baselines."""

    out: str | None = out_field(
        "JSON report to write (the Markdown table and config.yaml go beside it)",
        aliases=(Alias("--output"),),
    )
    device: str = device_field()
    precision: str = precision_field(aliases=(Alias("--dtype"),))
    size: str = option("480x640", "camera frame HxW")
    models: list[str] = option(list(DEFAULT_MODELS), "rows to measure")
    runs: int = option(20, "timed runs per model")
    warmup: int = option(3, "untimed runs first")
    fast_paths: list[str] = option(
        [], "prompt paths to try (none: all for the device; see geomprompt.benchmark.fast)"
    )
    compile: bool = option(True, "include the torch.compile paths (slow to build)")
    threads: int | None = option(None, "torch CPU threads (none: torch's choice)")
    seed: int = seed_field("seed of the random inputs and weights")
    prompt_checkpoint: str | None = prompt_checkpoint_field(
        help="GeomPrompt checkpoint (none: random weights; latency does not depend on them)"
    )
    recovery_checkpoint: str | None = recovery_checkpoint_field()
    segmenter: str | None = segmenter_field(
        help=f"segmenter whose --segmenter-checkpoint is given: {' or '.join(BENCH_SEGMENTERS)}"
    )
    segmenter_checkpoint: str | None = segmenter_checkpoint_field(
        aliases=(
            _segmenter_alias("--dformer-checkpoint", "dformer_base"),
            _segmenter_alias("--geminifusion-checkpoint", "geminifusion_mit_b3"),
        )
    )
    da2_small: str | None = option(None, "local transformers folder of Depth-Anything-V2-Small-hf")
    da2_base: str | None = option(None, "local transformers folder of Depth-Anything-V2-Base-hf")
    metric3d_onnx: str | None = option(None, "Metric3Dv2 ViT-S ONNX file (metric3d_vits needs it)")
    router: str | None = option(
        None,
        "router folder of `geomprompt fit-router` whose health check is timed (none: the "
        "statistics)",
    )
    judge: str | None = option(
        None,
        "a `geomprompt demo --out DIR` folder: its trained segmenter and GeomPrompt judge each "
        "prompt path (segmentation agreement, demo mIoU change) and pick the fastest",
    )
    calibration_frames: int = option(300, "--judge: its train frames that calibrate INT8")
    frame_threads: list[str] = option(
        ["1", "all"], "thread counts of the whole-frame table (1, all, N; none: skip it)"
    )
    frame_runs: int = option(5, "timed runs per callable in the whole-frame table")

    def check(self) -> None:
        """Ranges of the settings (see :func:`geomprompt.config.check_config`)."""
        from geomprompt import checks as c

        c.at_least(self, 1, "runs", "threads", "calibration_frames", "frame_runs")
        for t in self.frame_threads:
            if t not in ("all", "none") and not (t.isdigit() and int(t) >= 1):
                raise ValueError(
                    f"--frame-threads {','.join(self.frame_threads)}: expected positive thread "
                    "counts or 'all', e.g. --frame-threads 1,all"
                )
        c.at_least(self, 0, "warmup", "seed")
        h, w = c.hw(self, "size")
        if min(h, w) < 32:
            raise ValueError(
                f"--size {self.size}: expected a camera frame of at least 32x32 (HxW); the "
                f"segmenters pad to multiples of 32, so {h}x{w} would be measured as "
                f"{-(-h // 32) * 32}x{-(-w // 32) * 32}"
            )


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, BenchConfig)


def run_bench_config(cfg: BenchConfig) -> dict:
    """Measure as ``cfg`` says; writes ``cfg.out`` (JSON), its ``.md`` table and
    ``.config.yaml``; returns the report."""
    import torch

    from geomprompt import checks, runtime
    from geomprompt.benchmark.bench import run_bench
    from geomprompt.benchmark.fast import FAST_PATHS
    from geomprompt.config import check_config
    from geomprompt.utils import atomic_write, parse_hw, write_json

    check_config(cfg)
    checks.output_file("--out", cfg.out, "bench.json")
    unknown = [p for p in cfg.fast_paths if p not in FAST_PATHS]
    if unknown:
        raise ValueError(
            f"--fast-paths: unknown path(s) {', '.join(unknown)}; choose from "
            f"{', '.join(FAST_PATHS)}"
        )
    checks.checkpoints_in_use(cfg, "bench")
    if cfg.segmenter_checkpoint and cfg.segmenter not in BENCH_SEGMENTERS:
        raise ValueError(
            f"--segmenter-checkpoint needs --segmenter {' or '.join(BENCH_SEGMENTERS)} "
            f"(the segmenters of the efficiency table), got {cfg.segmenter}"
        )
    if cfg.judge:  # a missing or unfinished judge is said before any long work
        from geomprompt.benchmark.judge import load_judge

        load_judge(cfg.judge, max_images=1)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    checkpoints = {
        "geomprompt": cfg.prompt_checkpoint,
        "geomprompt_recovery": cfg.recovery_checkpoint,
        "da2_vits": cfg.da2_small,
        "da2_vitb": cfg.da2_base,
        "da2_vitb_plain_attn": cfg.da2_base,
    }
    if cfg.segmenter_checkpoint:
        checkpoints[cfg.segmenter] = cfg.segmenter_checkpoint
    report = run_bench(
        models=list(cfg.models),
        size=parse_hw(cfg.size),
        device=cfg.device,
        precision=cfg.precision,
        runs=cfg.runs,
        warmup=cfg.warmup,
        fast_paths=list(cfg.fast_paths) or None,
        compile=cfg.compile,
        checkpoints={k: v for k, v in checkpoints.items() if v},
        metric3d_onnx=cfg.metric3d_onnx,
        seed=cfg.seed,
        judge=cfg.judge,
        calibration_frames=cfg.calibration_frames,
        frame_threads=[
            runtime.cpu_cores() if t == "all" else int(t) for t in cfg.frame_threads if t != "none"
        ],
        frame_runs=cfg.frame_runs,
        router=cfg.router,
        progress=lambda msg: print(f"[bench] {msg}", file=sys.stderr, flush=True),
    )
    out = Path(cfg.out)
    write_json(out, report)
    md = out.with_suffix(".md")
    atomic_write(md, lambda p: p.write_text(report["markdown"]))
    write_config(cfg, out.with_suffix(".config.yaml"))
    print(report["markdown"])
    for name, ok in report["checks"].items():
        print(f"{name}: {'yes' if ok else 'NO'}")
    print(f"wrote {out} and {md}")
    return report


def _run(args: argparse.Namespace) -> int:
    run_bench_config(config_from_args(args, BenchConfig))
    return 0


COMMANDS = {"bench": ("efficiency benchmark: params, MACs, latency, memory", _add, _run)}

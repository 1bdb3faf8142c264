"""The config of ``geomprompt bench``: its flags, its YAML keys and ``<out>.config.yaml``."""

from __future__ import annotations

from dataclasses import dataclass

from geomprompt.benchmark import DEFAULT_MODELS
from geomprompt.config import (
    device_field,
    force_field,
    option,
    out_field,
    precision_field,
    prompt_checkpoint_field,
    recovery_checkpoint_field,
    seed_field,
    segmenter_checkpoint_field,
    segmenter_field,
)

__all__ = ["BENCH_SEGMENTERS", "BenchConfig"]

#: The segmenters of the efficiency table (random weights unless a checkpoint is given).
BENCH_SEGMENTERS = ("dformer_base", "geminifusion_mit_b3", "dformerv2_base")


@dataclass
class BenchConfig:
    """``geomprompt bench``: parameters, multiply-adds and latency against the baselines."""

    out: str | None = out_field(
        "JSON report to write (the Markdown table and config.yaml go beside it)"
    )
    force: bool = force_field("replace a report already at --out (and its .md, .config.yaml)")
    device: str = device_field()
    precision: str = precision_field()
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
    segmenter_checkpoint: str | None = segmenter_checkpoint_field()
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
        self._check_names()
        h, w = c.hw(self, "size")
        if min(h, w) < 32:
            raise ValueError(
                f"--size {self.size}: expected a camera frame of at least 32x32 (HxW); the "
                f"segmenters pad to multiples of 32, so {h}x{w} would be measured as "
                f"{-(-h // 32) * 32}x{-(-w // 32) * 32}"
            )

    def _check_names(self) -> None:
        """``--models``, ``--fast-paths`` and ``--segmenter`` name things bench has."""
        from geomprompt.benchmark.fast import FAST_PATHS

        if not self.models:
            raise ValueError(
                f"--models: expected at least one row to measure, from {', '.join(DEFAULT_MODELS)}"
            )
        unknown = sorted(set(self.models) - set(DEFAULT_MODELS))
        if unknown:
            raise ValueError(
                f"unknown bench model(s) {unknown}; choose from {list(DEFAULT_MODELS)}"
            )
        unknown = [p for p in self.fast_paths if p not in FAST_PATHS]
        if unknown:
            raise ValueError(
                f"--fast-paths: unknown path(s) {', '.join(unknown)}; choose from "
                f"{', '.join(FAST_PATHS)}"
            )
        if self.segmenter_checkpoint and self.segmenter not in BENCH_SEGMENTERS:
            raise ValueError(
                f"--segmenter-checkpoint needs --segmenter {' or '.join(BENCH_SEGMENTERS)} "
                f"(the segmenters of the efficiency table), got {self.segmenter}"
            )

    def frame_thread_counts(self) -> list[int]:
        """``--frame-threads`` as numbers: ``all`` is this machine's cores (not the thread count
        ``--threads`` set), ``none`` skips the whole-frame table (``[]``)."""
        from geomprompt import runtime

        return [runtime.cpu_cores() if t == "all" else int(t) for t in self.frame_threads
                if t != "none"]  # fmt: skip

    def checkpoints(self) -> dict[str, str]:
        """The given weights per row key."""
        given = {
            "geomprompt": self.prompt_checkpoint,
            "geomprompt_recovery": self.recovery_checkpoint,
            "da2_vits": self.da2_small,
            "da2_vitb": self.da2_base,
            "da2_vitb_plain_attn": self.da2_base,
        }
        if self.segmenter_checkpoint:
            given[str(self.segmenter)] = self.segmenter_checkpoint
        return {k: v for k, v in given.items() if v}

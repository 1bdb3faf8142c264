"""``geomprompt eval`` and ``geomprompt sweep``: the paper's evaluations from the command line.

Both run under ``torchrun`` as well (every process takes every N-th image; the first writes).
Their flags and ``--config`` YAML keys are the fields of
:class:`~geomprompt.evaluation.config.EvalConfig` / :class:`~.config.SweepConfig`; the resolved
config is written next to the result.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from geomprompt.config import add_config_arguments, check_config, config_from_args, write_config
from geomprompt.evaluation.config import EvalConfig, EvalOptions, SweepConfig, evaluate_kwargs

#: Depth sources that feed the dataset's own depth files to the segmenter.
_READS_DEPTH = ("gt", "broken", "recovery", "auto")


def _add_eval(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, EvalConfig)
    from geomprompt.evaluation.depth_sources import DEPTH_SOURCES, ROUTED_SOURCES

    sources = {**DEPTH_SOURCES, **ROUTED_SOURCES}
    action = next(a for a in p._actions if a.dest == "depth_source")
    action.choices = tuple(sources)
    action.help = "; ".join(f"{k}: {v}" for k, v in sources.items()) + " (required)"


def _check_inputs(cfg: EvalOptions, command: str, reads_depth: bool) -> None:
    """What can be checked before the segmenter is loaded: the settings, the checkpoints (a run
    folder's said aloud when it is not ``best/``; each the kind its flag takes) and the split
    (building the dataset decodes its first depth file, which says a note on its scale)."""
    from geomprompt import checks

    check_config(cfg)
    checks.checkpoints_in_use(cfg, command)
    checks.segmenter_of(cfg)
    if reads_depth and isinstance(cfg.data, str) and Path(cfg.data).is_dir():
        from geomprompt.data import RGBDDataset

        dataset = RGBDDataset(cfg.data, cfg.split)
        if cfg.scales and len(dataset):
            checks.scales_fit(cfg.scales, dataset.entries[0].rgb)


def run_eval(cfg: EvalConfig) -> dict[str, Any]:
    """Evaluate as ``cfg`` says and write ``cfg.out`` (the result), its ``.config.yaml`` and,
    with ``examples``, its ``.examples.npz``; returns the result (on every process)."""
    from geomprompt import checks, runtime
    from geomprompt.evaluation.depth_sources import DEPTH_SOURCES, check_source_arguments
    from geomprompt.evaluation.evaluate import evaluate, write_result

    checks.output_file("--out", cfg.out, "result.json")
    from geomprompt.outputs import claim

    claim([Path(cfg.out)], cfg.force)  # the console script checked its .config.yaml too
    if cfg.depth_source in DEPTH_SOURCES:  # auto checks its own flags
        check_source_arguments(
            cfg.depth_source,
            cfg.corruption,
            cfg.severity,
            cfg.prompt_checkpoint,
            cfg.recovery_checkpoint,
        )
    if cfg.router is not None:  # a damaged router is said now, not after the images
        from geomprompt.routing.router import load_router

        load_router(cfg.router)
    _check_inputs(cfg, "eval", cfg.depth_source in _READS_DEPTH)
    with runtime.process_group(cfg.device) as info:
        options = evaluate_kwargs(cfg)
        options.pop("data")
        options["device"] = info.device
        result = evaluate(
            cfg.data,
            depth_source=cfg.depth_source,
            prompt_checkpoint=cfg.prompt_checkpoint,
            recovery_checkpoint=cfg.recovery_checkpoint,
            corruption=cfg.corruption,
            severity=cfg.severity,
            depth_model=cfg.depth_model,
            focal=cfg.focal,
            examples=cfg.examples if info.is_main else 0,
            label=cfg.label,
            **({"router": cfg.router} if cfg.depth_source == "auto" else {}),
            **options,
        )
        if info.is_main:
            out = write_result(cfg.out, result)
            write_config(cfg, out.with_suffix(".config.yaml"))
            cons = f"(all classes; {result['miou_present']:.2f} over present classes)"
            print(
                f"{result['segmenter']} / {result['depth_source']} / {result['protocol']}: "
                f"mIoU {result['miou']:.2f} {cons}, PA {result['pixel_accuracy']:.2f}, "
                f"mAcc {result['mean_accuracy']:.2f} on {result['num_images']} images -> {out}"
            )
        runtime.barrier()
    return result


def _run_eval(args: argparse.Namespace) -> int:
    run_eval(config_from_args(args, EvalConfig))
    return 0


def _add_sweep(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, SweepConfig)


def run_sweep_config(cfg: SweepConfig) -> list[dict[str, Any]]:
    """Run (or resume) the sweep ``cfg`` describes; writes ``cfg.out``'s ``cells/``,
    ``sweep.json``, ``sweep.csv``, ``config.yaml`` and (``figure``, with matplotlib)
    ``robustness.png``: without matplotlib one line says the figure is skipped, first."""
    from geomprompt import checks, runtime
    from geomprompt.evaluation.sweep import run_sweep
    from geomprompt.extras import figures_available

    checks.output_folder("--out", cfg.out)
    _check_inputs(cfg, "sweep", True)
    draw = cfg.figure and figures_available("geomprompt sweep")
    with runtime.process_group(cfg.device) as info:
        options = evaluate_kwargs(cfg)
        for key in ("data", "segmenter", "segmenter_checkpoint"):
            options.pop(key)
        options["device"] = info.device
        rows = run_sweep(
            cfg.data,
            cfg.segmenter,
            cfg.segmenter_checkpoint,
            cfg.recovery_checkpoint,
            cfg.out,
            corruptions=cfg.corruptions,
            severities=cfg.severities,
            sources=cfg.sources,
            references=cfg.references,
            resume=cfg.resume,
            **options,
        )
        if info.is_main:
            out = Path(cfg.out)
            write_config(cfg, out / "config.yaml")
            summary = [{k: v for k, v in r.items() if k != "confusion_matrix"} for r in rows]
            if draw and any(r["corruption"] for r in summary):
                from geomprompt.reports.figures import robustness_figure

                robustness_figure(summary, out / "robustness.png")
            print(f"{len(rows)} cells -> {out / 'sweep.csv'}")
        runtime.barrier()
    return rows


def _run_sweep(args: argparse.Namespace) -> int:
    run_sweep_config(config_from_args(args, SweepConfig))
    return 0


COMMANDS = {
    "eval": ("evaluate a frozen segmenter with one depth source", _add_eval, _run_eval),
    "sweep": (
        "robustness sweep: corruptions x severities, degraded depth vs Recovery",
        _add_sweep,
        _run_sweep,
    ),
}

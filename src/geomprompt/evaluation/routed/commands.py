"""``geomprompt fit-router`` and ``geomprompt stream-eval``: depth-failure-aware routing fitted
(:mod:`~geomprompt.evaluation.routed.fit`) and measured (:mod:`~geomprompt.evaluation.routed.stream_eval`) on a
dataset.

    geomprompt fit-router --data DIR --segmenter dformer_tiny --segmenter-checkpoint runs/seg \
        --prompt-checkpoint runs/gp --recovery-checkpoint runs/rec --out runs/router
    geomprompt stream-eval --data DIR --segmenter dformer_tiny --segmenter-checkpoint runs/seg \
        --prompt-checkpoint runs/gp --recovery-checkpoint runs/rec --router runs/router \
        --out stream/

Flags come from :class:`~geomprompt.evaluation.routed.config.FitRouterConfig` and
:class:`~geomprompt.evaluation.routed.config.StreamEvalConfig`; the resolved config is written beside the
outputs.
"""

from __future__ import annotations

import argparse

from geomprompt.config import add_config_arguments, config_from_args
from geomprompt.evaluation.routed.config import FitRouterConfig, StreamEvalConfig

__all__ = ["COMMANDS"]


def _add_fit(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, FitRouterConfig)


def _run_fit(args: argparse.Namespace) -> int:
    from geomprompt.evaluation.routed.fit import fit_router

    cfg = config_from_args(args, FitRouterConfig)
    fit = fit_router(cfg)
    scores = ", ".join(f"{k} {v:.2f}" for k, v in fit["validation_miou"].items())
    print(
        f"{cfg.segmenter}: router fitted on {fit['frames']} validation frames ({scores}; oracle "
        f"{fit['oracle_miou']:.2f} mIoU), chosen {fit['chosen']} (health estimator {fit['estimator']}) -> "
        f"{cfg.out}/router.json"
    )
    return 0


def _add_stream(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, StreamEvalConfig)


def _run_stream(args: argparse.Namespace) -> int:
    from geomprompt.evaluation.routed.stream_eval import run_stream_eval, stream_markdown

    cfg = config_from_args(args, StreamEvalConfig)
    result = run_stream_eval(cfg)
    print(stream_markdown(result))
    print(f"-> {cfg.out}/stream.json")
    return 0


COMMANDS = {
    "fit-router": (
        "fit the per-frame depth-health router (sensor / Recovery / GeomPrompt) on validation data",
        _add_fit,
        _run_fit,
    ),
    "stream-eval": (
        "mixed-failure stream: fixed routes vs auto vs oracle, routing and health confusion",
        _add_stream,
        _run_stream,
    ),
}

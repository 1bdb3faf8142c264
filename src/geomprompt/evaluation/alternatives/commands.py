"""``geomprompt alternatives``: the alternatives to GeomPrompt when depth fails, measured side by
side on one dataset.

    geomprompt alternatives --data DIR --segmenter dformer_tiny --segmenter-checkpoint runs/seg \
        --prompt-checkpoint runs/gp --recovery-checkpoint runs/rec --router runs/router \
        --dropout-checkpoint runs/seg_dropout --rgb-only-checkpoint runs/seg_rgb --out alt/

Flags come from :class:`~geomprompt.evaluation.alternatives.config.AlternativesConfig`; the
resolved config is written beside the table.
"""

from __future__ import annotations

import argparse

from geomprompt.config import add_config_arguments, config_from_args
from geomprompt.evaluation.alternatives.config import AlternativesConfig

__all__ = ["COMMANDS"]


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, AlternativesConfig)


def _run(args: argparse.Namespace) -> int:
    from geomprompt.evaluation.alternatives import alternatives_markdown, run_alternatives

    cfg = config_from_args(args, AlternativesConfig)
    result = run_alternatives(cfg)
    print(alternatives_markdown(result))
    print(f"-> {cfg.out}/alternatives.json")
    return 0


COMMANDS = {
    "alternatives": (
        "sensor depth, zeros, GeomPrompt, Recovery, auto, modality dropout, an RGB-only model "
        "and a held depth frame side by side: mIoU per depth condition and cost",
        _add,
        _run,
    ),
}

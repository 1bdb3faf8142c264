"""``geomprompt models``: list the registered models and the official checkpoints."""

from __future__ import annotations

import argparse


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("pattern", nargs="?", default="", help="only names containing this")
    p.add_argument(
        "--official", action="store_true", help="also list the official checkpoint files"
    )


def _run(args: argparse.Namespace) -> int:
    from geomprompt.models import list_models
    from geomprompt.models.official import OFFICIAL_CHECKPOINTS

    for name in list_models(args.pattern):
        print(name)
    if args.official:
        print("\nofficial checkpoints (manual download; pass the file to --segmenter-checkpoint):")
        for key, c in OFFICIAL_CHECKPOINTS.items():
            if args.pattern in key:
                print(
                    f"  {key:32s} {c.filename:28s} {c.num_classes} classes, reported "
                    f"{c.reported_miou} mIoU ({c.protocol} protocol), {c.licence}; {c.source}"
                )
    return 0


COMMANDS = {"models": ("list the registered models", _add, _run)}

"""``geomprompt synth``: write a procedural RGB-D scene dataset in the SUN RGB-D layout."""

from __future__ import annotations

import argparse


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="folder to write (RGB/, Depth/, labels/, train.txt, test.txt)")
    p.add_argument("--train", type=int, default=400, help="training images")
    p.add_argument("--test", type=int, default=100, help="test images")
    p.add_argument("--size", default="96x128", help="image size HxW")
    p.add_argument("--seed", type=int, default=0, help="seed (the dataset is a function of it)")
    p.add_argument("--workers", type=int, default=1, help="processes")


def _run(args: argparse.Namespace) -> int:
    from geomprompt.data.synth import generate_dataset
    from geomprompt.utils import parse_hw

    out = generate_dataset(
        args.out,
        args.train,
        args.test,
        size=parse_hw(args.size),
        seed=args.seed,
        workers=args.workers,
    )
    print(f"wrote {args.train} train + {args.test} test scenes to {out}")
    return 0


COMMANDS = {"synth": ("write procedural indoor RGB-D scenes in the SUN RGB-D layout", _add, _run)}

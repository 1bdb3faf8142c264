"""``geomprompt demo``: the paper's effect end to end on generated RGB-D scenes, on a CPU.

Its flags are the fields of :class:`DemoConfig` (:func:`geomprompt.config.add_config_arguments`):
``--out`` (required), ``--quick``, ``--seed``, ``--data``, ``--device``, ``--sequential``,
``--segmenters A,B,...``, where the jobs run (``--executor``, the ``--slurm-*`` and ``--*-per-run``
flags of :class:`geomprompt.cluster.options.ClusterConfig`) and ``--config FILE.yaml``; the
resolved config is written to ``OUT/config.yaml``.

The demo has no ``--workers``: every other command's ``--workers`` is its data-loader processes,
but the demo's jobs are themselves the parallelism (one-thread processes, one per core) and read
their images in-process, which is how its numbers are made.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

from geomprompt.cluster.options import ClusterConfig
from geomprompt.config import (
    add_config_arguments,
    config_from_args,
    data_field,
    device_field,
    force_field,
    option,
    out_field,
    seed_field,
    write_config,
)
from geomprompt.demo.plan import SEGMENTERS, check_segmenters

__all__ = ["DemoConfig"]


@dataclass
class DemoConfig(ClusterConfig):
    """``geomprompt demo``: generate scenes, train two small segmenters, run the paper's plan at
    demo scale on them, write ``report.md`` and ``results.json``."""

    out: str | None = out_field(
        "output folder (data/, runs/, results/, sweeps/, figures/, report.md, results.json)"
    )
    force: bool = force_field(
        "write into an --out that holds files no earlier demo wrote (a demo's own folder is "
        "continued without it)"
    )
    quick: bool = option(False, "the five-minute plan (fewer images and epochs)")
    seed: int = seed_field("seed of the generated data and of every training")
    data: str | None = data_field(
        required=False, help="use this dataset (SUN RGB-D layout) instead of generating one"
    )
    device: str = device_field()
    sequential: bool = option(
        False,
        "run the jobs one after the other in this process, not on one-thread worker "
        "processes (one per core)",
    )
    segmenters: list[str] = option(
        list(SEGMENTERS),
        "frozen segmenters to train and prompt, comma-separated registered names (add "
        "dformerv2_tiny for the third family; each one adds about half the demo's time)",
    )
    warm_start_epochs: int = option(
        0,
        "pretrain one ViT for this many epochs on the generated training scenes' depth "
        "(pretrain-encoder), which every prompt module then starts from in place of ImageNet "
        "weights; 0: randomly initialised ViTs",
    )

    def check(self) -> None:
        from geomprompt import checks

        self.check_cluster()
        check_segmenters(self.segmenters)
        checks.at_least(self, 0, "warm_start_epochs")


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, DemoConfig)


def _run(args: argparse.Namespace) -> int:
    from geomprompt.demo import run_demo
    from geomprompt.demo.run import check_demo_inputs

    cfg = config_from_args(args, DemoConfig)
    check_demo_inputs(cfg.out, cfg.data)
    Path(cfg.out).mkdir(parents=True, exist_ok=True)
    write_config(cfg, Path(cfg.out) / "config.yaml")
    own = {f.name for f in dataclasses.fields(ClusterConfig)} | {"force"}
    given = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in own}
    run_demo(**given, segmenters=tuple(cfg.segmenters), cluster=ClusterConfig.of(cfg))
    return 0


COMMANDS = {
    "demo": ("the whole method end to end on generated RGB-D scenes (CPU, minutes)", _add, _run)
}

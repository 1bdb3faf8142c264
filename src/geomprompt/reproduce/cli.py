"""``geomprompt reproduce``: the paper's experiment plan as one command.

``--list`` lists the experiments, ``--print`` writes the plan as a shell script to stdout, and
without either it runs the plan resumably (see :mod:`geomprompt.reproduce.runner`), one run after
the other or, with ``--jobs N``, up to N runs at once on worker processes, or with ``--executor
slurm`` as sbatch jobs through submitit (``docs/cluster.md``); ``--status OUT`` says what became
of each run. The flags are the fields of :class:`ReproduceConfig` (``--config FILE`` reads them
from YAML).
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geomprompt.cluster.options import ClusterConfig
from geomprompt.config import (
    add_config_arguments,
    config_from_args,
    data_field,
    device_field,
    force_field,
    option,
    out_field,
    precision_field,
    seed_field,
    workers_field,
)
from geomprompt.reproduce.experiments import EXPERIMENTS

__all__ = ["ReproduceConfig", "plan_from_config"]


@dataclass
class ReproduceConfig(ClusterConfig):
    """``geomprompt reproduce``: every training, evaluation and sweep of the paper."""

    data: str | None = data_field(
        required=False, help="SUN RGB-D root (RGB/, Depth/, labels/, train.txt, test.txt)"
    )
    out: str | None = out_field("folder of the runs, results, sweeps and report", required=False)
    force: bool = force_field(
        "run the plan in an --out that holds files no earlier reproduce wrote (its own "
        "folder is continued without it)"
    )
    dformer_checkpoint: str | None = option(
        None, "the official SUNRGBD_DFormer_Base.pth (`geomprompt models --official`)"
    )
    geminifusion_checkpoint: str | None = option(
        None, "the official GeminiFusion MiT-B3 SUN RGB-D file mit-b3.pth.tar"
    )
    dformerv2_checkpoint: str | None = option(
        None,
        "beyond the paper: the official DFormerv2_Base_SUNRGBD.pth adds DFormerv2-B (depth as "
        "an attention prior) to the main and controls experiments",
    )
    experiments: list[str] = option(
        list(EXPERIMENTS), "experiments to plan (names from --list, or experiment .yaml files)"
    )
    depth_anything_model: str | None = option(
        None, "da2: local folder of Depth-Anything-V2-Base-hf (relative depth)"
    )
    depth_anything_metric_model: str | None = option(
        None, "da2-metric-indoor: local folder of Depth-Anything-V2-Metric-Indoor-Base-hf"
    )
    metric3d_onnx: str | None = option(None, "metric3d: the Metric3Dv2 ViT-S ONNX file")
    encoder_weights: str | None = option(
        None,
        "a timm state-dict file of the pretrained ViT-S/16 every GeomPrompt and Recovery "
        "training starts its encoder from (none: a random initialisation)",
    )
    nproc_per_node: int = option(1, "processes per training run (>1: torchrun)")
    jobs: int = option(
        1,
        "runs at a time: 1 runs them one after the other in this process; N runs up to N at "
        "once on worker processes (each with cores/N threads), each run as soon as the runs it "
        "needs are done",
    )
    val_split: str = option(
        "auto",
        "training validation split: auto (carved from train) or test (the authors' choice, "
        "which picks the best checkpoint on test data)",
    )
    every_segmenter: bool = option(
        False, "run Recovery and the ablations on every segmenter (the paper: DFormer only)"
    )
    device: str = device_field()
    precision: str = precision_field()
    seed: int = seed_field("seed of every training and evaluation")
    workers: int = workers_field()

    def check(self) -> None:
        """An empty ``--experiments`` plans nothing: an error (see
        :func:`geomprompt.config.check_config`); the cluster settings as SLURM reads them."""
        self.check_cluster()
        if not self.experiments:
            raise ValueError(
                f"--experiments: expected at least one experiment, e.g. {', '.join(EXPERIMENTS)} "
                "(`geomprompt reproduce --list`)"
            )


def plan_from_config(cfg: ReproduceConfig, out: str | None = None):
    """The plan of ``cfg``: the paper's segmenters with the given files and settings."""
    from geomprompt.reproduce.experiments import build_plan, paper_segmenters

    common = {"device": cfg.device, "precision": cfg.precision, "seed": cfg.seed}
    common["workers"] = cfg.workers
    overrides: dict[str, Any] = {
        "train": {
            **common,
            "val_split": cfg.val_split,
            **({"encoder_weights": cfg.encoder_weights} if cfg.encoder_weights else {}),
        },
        "eval": dict(common),
        "sweep": dict(common),
    }
    segmenters = paper_segmenters(
        {
            "dformer": cfg.dformer_checkpoint,
            "geminifusion": cfg.geminifusion_checkpoint,
            "dformerv2": cfg.dformerv2_checkpoint,
        }
    )
    baselines = {
        "da2": cfg.depth_anything_model,
        "da2-metric-indoor": cfg.depth_anything_metric_model,
        "metric3d": cfg.metric3d_onnx,
    }
    if cfg.nproc_per_node < 1:
        raise ValueError(f"--nproc-per-node must be at least 1, got {cfg.nproc_per_node}")
    if cfg.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {cfg.jobs}")
    return build_plan(
        out or cfg.out or "OUT",
        cfg.data,
        segmenters,
        cfg.experiments,
        overrides=overrides,
        baselines=baselines,
        nproc_per_node=cfg.nproc_per_node,
        every_segmenter=cfg.every_segmenter,
    )


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, ReproduceConfig)
    what = p.add_mutually_exclusive_group()
    what.add_argument(
        "--list", action="store_true", help="list the experiments and the runs each holds"
    )
    what.add_argument(
        "--print", action="store_true", help="write the plan as a shell script to stdout"
    )
    what.add_argument(
        "--status",
        metavar="OUT",
        help="what became of each run of the plan in OUT: waiting, queued, running, finished, "
        "failed (its log's last lines, the command to rerun it), requeued N times",
    )


def list_experiments() -> str:
    """One line per shipped experiment: name, runs and steps (alone), description."""
    from geomprompt.reproduce.experiments import build_plan, load_experiment, shipped_experiments

    lines = []
    names = shipped_experiments()
    width = max(len(n) for n in names)
    for name in names:
        plan = build_plan("OUT", None, experiments=[name], report=False)
        exp = load_experiment(name)
        lines.append(
            f"{name:{width}s} {len(plan):3d} runs {plan.steps:7d} optimizer steps  "
            f"{exp.description}"
        )
    lines.append(
        "(runs and steps of each alone on the paper's segmenters; shared runs are planned once)"
    )
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    if args.list:
        print(list_experiments())
        return 0
    if args.status:
        from geomprompt.cluster.status import format_status, plan_status

        print(format_status(plan_status(args.status)))
        return 0
    cfg = config_from_args(args, ReproduceConfig)
    if args.print:
        sys.stdout.write(plan_from_config(cfg).script())
        return 0
    missing = [f for f, v in (("--data", cfg.data), ("--out", cfg.out)) if not v]
    if missing:
        raise ValueError(f"running the plan needs {' and '.join(missing)} (--print does not)")
    from geomprompt.outputs import continued
    from geomprompt.reproduce.runner import run_plan

    continued(Path(cfg.out), "reproduce", cfg.force)
    plan = plan_from_config(cfg)
    print(f"[reproduce] {plan.summary()} -> {plan.out}")
    status = run_plan(plan, jobs=cfg.jobs, log=lambda line: print(line, flush=True), cluster=cfg)
    skipped = [f"  {name}: {why}" for name, why in status.items() if why.startswith("skipped")]
    failed = [f"  {name}: {why}" for name, why in status.items() if why.startswith("failed")]
    ran = sum(1 for v in status.values() if v == "ran")
    done = sum(1 for v in status.values() if v == "done")
    print(f"[reproduce] {ran} ran, {done} were done, {len(skipped)} skipped, {len(failed)} failed")
    if skipped or failed:
        print("\n".join(skipped + failed))
    if failed:
        print(f"[reproduce] `geomprompt reproduce --status {plan.out}` shows their logs")
    return 1 if failed else 0


COMMANDS = {
    "reproduce": (
        "the paper's experiments: list them, print the plan as a script, or run it resumably",
        _add,
        _run,
    )
}

"""Runs and plans: one command per run, a plan as the ordered list of them, and its script.

A :class:`Run` is one ``geomprompt`` command of the paper's experiment plan: its kind (``train``,
``eval``, ``sweep`` or ``report``), where it writes under the plan's output folder, its config
(a :class:`~geomprompt.training.config.PromptTrainConfig`,
:class:`~geomprompt.evaluation.config.EvalConfig`, :class:`~geomprompt.evaluation.config.SweepConfig`
or :class:`~geomprompt.reports.cli.ReportConfig`), the runs it needs and the optimizer steps it holds. A :class:`Plan`
renders itself as a shell script (:meth:`Plan.script`) whose header counts runs and steps.

Optimizer steps are counted as the training loop's sampler
(:class:`~geomprompt.training.sampler.StepBatchSampler`) takes them: ``epochs x (train images //
global batch)``, where the train images are the lines of ``DATA/train.txt`` less the validation
images carved from it (``val_split=auto``), and the global batch is ``batch_size x accumulation
x processes`` with ``accumulation = max(1, effective_batch // (batch_size x processes))``.
"""

from __future__ import annotations

import dataclasses
import shlex
import textwrap
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geomprompt.config import to_flags

__all__ = [
    "KINDS",
    "SUNRGBD_TRAIN_IMAGES",
    "Plan",
    "Run",
    "count_split",
    "optimizer_steps",
    "steps_per_epoch",
    "train_images",
]

KINDS = ("train", "train-segmenter", "eval", "sweep", "alternatives", "report")
#: Lines of SUN RGB-D's ``train.txt`` (used when the dataset is not at hand, e.g. for ``--print``).
SUNRGBD_TRAIN_IMAGES = 5285


# ------------------------------------------------------------------------------ steps
def count_split(data: str | Path | None, split: str = "train") -> int | None:
    """Images listed in ``data/<split>.txt`` (blank and ``#`` lines skipped, as the dataset reads
    it), or ``None`` when the file is not there."""
    if data is None:
        return None
    path = Path(data) / f"{split}.txt"
    if not path.is_file():
        return None
    lines = (line.strip() for line in path.read_text().splitlines())
    return sum(1 for line in lines if line and not line.startswith("#"))


def train_images(n_split: int, cfg: Any) -> int:
    """Images the training loop trains on: the split less the carved validation images."""
    if getattr(cfg, "val_split", "auto") != "auto":
        return n_split
    n_val = max(1, int(round(cfg.val_fraction * n_split)))
    return n_split - n_val


def steps_per_epoch(n_train: int, batch_size: int, effective_batch: int, world: int = 1) -> int:
    """Optimizer steps per epoch, as :class:`StepBatchSampler` makes them (the tail that does not
    fill a whole step is dropped)."""
    accum = max(1, effective_batch // (batch_size * world))
    return n_train // (batch_size * accum * world)


def optimizer_steps(cfg: Any, n_split: int, world: int = 1) -> int:
    """Optimizer steps of a whole training run of ``cfg`` on a train split of ``n_split``."""
    n = train_images(n_split, cfg)
    return cfg.epochs * steps_per_epoch(n, cfg.batch_size, cfg.effective_batch, world)


# ------------------------------------------------------------------------------- runs
@dataclass
class Run:
    """One command of a plan.

    Attributes:
        kind: ``train``, ``train-segmenter``, ``eval``, ``sweep``, ``alternatives`` or
            ``report``.
        name: unique id within the plan: the output path relative to the plan's folder
            (``runs/dformer_base/geomprompt``, ``results/dformer_base/gt.json``,
            ``sweeps/dformer_base``, ``report``).
        path: where it writes: the run folder (train, sweep, report) or the result JSON (eval).
        config: the command's config dataclass.
        experiment: the experiment that first asked for it.
        segmenter: the segmenter key (``dformer``, ``geminifusion``); ``None`` for the report.
        needs: names of the runs whose outputs it reads.
        steps: optimizer steps it holds (training only).
        missing: flags of ``reproduce`` it needs but was not given (it is skipped when running).
        row: what it stands for in the paper's tables: ``(segmenter model, what)``, ``what``
            being a depth source, ``geomprompt``/``recovery`` (training), an ablation name or
            ``sweep``.
    """

    kind: str
    name: str
    path: Path
    config: Any
    experiment: str
    segmenter: str | None = None
    needs: tuple[str, ...] = ()
    steps: int = 0
    missing: tuple[str, ...] = ()
    row: tuple[str, str] | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"run kind must be one of {', '.join(KINDS)}, got {self.kind!r}")

    @property
    def evaluations(self) -> int:
        """Evaluations over the test split it holds: 1 for an eval, the cells of a sweep."""
        if self.kind == "eval":
            return 1
        if self.kind != "sweep":
            return 0
        from geomprompt.corruptions import list_corruptions

        cfg = self.config
        corruptions = cfg.corruptions if cfg.corruptions is not None else list_corruptions()
        return len(corruptions) * len(cfg.severities) * len(cfg.sources) + len(cfg.references)

    @property
    def runnable(self) -> bool:
        """Everything it needs from the command line was given."""
        return not self.missing

    def argv(self, nproc_per_node: int = 1) -> list[str]:
        """The command line of this run (``torchrun ...`` for training on several processes)."""
        if self.kind == "report":
            cfg = self.config
            tail = to_flags(dataclasses.replace(cfg, results=[]))
            return ["geomprompt", "report", *cfg.results, *tail]
        flags = to_flags(self.config)
        if self.kind == "train" and nproc_per_node > 1:
            launcher = ["torchrun", f"--nproc_per_node={nproc_per_node}", "-m", "geomprompt"]
            return [*launcher, "train", *flags]
        return ["geomprompt", self.kind, *flags]

    def command(self, nproc_per_node: int = 1) -> str:
        return shlex.join(self.argv(nproc_per_node))


# ------------------------------------------------------------------------------- plans
@dataclass
class Plan:
    """The ordered runs of one or more experiments, writing under ``out``.

    Attributes:
        runs: in the order they run (every run after the runs it needs).
        out: the plan's output folder.
        experiments: the experiments it holds, in order.
        descriptions: experiment -> one-line description.
        nproc_per_node: processes per training run (the step counts assume it).
        notes: lines for the script's header (where the counts come from, what is missing).
    """

    runs: list[Run]
    out: Path
    experiments: list[str] = field(default_factory=list)
    descriptions: dict[str, str] = field(default_factory=dict)
    nproc_per_node: int = 1
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        seen: set[str] = set()
        for run in self.runs:
            if run.name in seen:
                raise ValueError(f"two runs named {run.name}")
            unknown = [n for n in run.needs if n not in seen]
            if unknown:
                raise ValueError(f"{run.name} needs {unknown}, which do not run before it")
            seen.add(run.name)

    def __iter__(self) -> Iterator[Run]:
        return iter(self.runs)

    def __len__(self) -> int:
        return len(self.runs)

    def get(self, name: str) -> Run:
        for run in self.runs:
            if run.name == name:
                return run
        raise KeyError(name)

    @property
    def steps(self) -> int:
        return sum(r.steps for r in self.runs)

    def of(self, experiment: str) -> list[Run]:
        return [r for r in self.runs if r.experiment == experiment]

    def groups(self) -> list[str]:
        """Experiments with runs, in order (``report`` last)."""
        names = [e for e in self.experiments if self.of(e)]
        extra = [r.experiment for r in self.runs if r.experiment not in names]
        return names + list(dict.fromkeys(extra))

    def summary(self, runs: Sequence[Run] | None = None) -> str:
        """``N runs (a train, b eval, ...), S optimizer steps, E evaluations``."""
        runs = self.runs if runs is None else list(runs)
        kinds = [
            f"{sum(r.kind == k for r in runs)} {k}" for k in KINDS if any(r.kind == k for r in runs)
        ]
        steps = sum(r.steps for r in runs)
        evaluations = sum(r.evaluations for r in runs)
        return (
            f"{_n(len(runs), 'run')} ({', '.join(kinds) or 'none'}), "
            f"{_n(steps, 'optimizer step')}, {_n(evaluations, 'evaluation')}"
        )

    def script(self) -> str:
        """The plan as a shell script: a header with the counts, then one command per run.

        Runs that need a flag of ``reproduce`` that was not given are written commented out,
        with a placeholder path and a note saying which flag.
        """
        lines = [
            "#!/usr/bin/env bash",
            "# The GeomPrompt paper's experiments (`geomprompt reproduce --print`).",
            f"# Plan: {self.summary()}.",
        ]
        for name in self.groups():
            lines.append(f"#   {name}: {self.summary(self.of(name))}")
            text = self.descriptions.get(name, "")
            if text:
                lines += [f"#       {part}" for part in textwrap.wrap(text, 88)]
        for note in self.notes:
            lines += [f"# {part}" for part in textwrap.wrap(note, 96)]
        lines += [
            "# `geomprompt reproduce` without --print runs the same commands resumably (what is done is",
            "# skipped, interrupted training resumes) and writes the report at the end.",
            "set -euo pipefail",
        ]
        current = None
        for run in self.runs:
            if run.experiment != current:
                current = run.experiment
                lines += ["", f"# ---- {current}"]
            trains = run.kind in ("train", "train-segmenter")
            extra = f", {_n(run.steps, 'optimizer step')}" if trains else ""
            if run.kind == "sweep":
                extra = f", {_n(run.evaluations, 'evaluation')}"
            lines.append(f"# {run.name}{extra}")
            command = run.command(self.nproc_per_node)
            if run.missing:
                lines.append(
                    f"# skipped when run: needs {' '.join(run.missing)} (placeholder below)"
                )
                lines.append(f"# {command}")
            else:
                lines.append(command)
        return "\n".join(lines) + "\n"


def _n(count: int, what: str) -> str:
    return f"{count} {what}" + ("" if count == 1 else "s")


def commands_of(script: str) -> list[str]:
    """The commands of a script made by :meth:`Plan.script`, commented-out ones included."""
    out = []
    for line in script.splitlines():
        text = line[2:] if line.startswith("# ") else line
        if text.startswith(("geomprompt ", "torchrun ")):
            out.append(text)
    return out

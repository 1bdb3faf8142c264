"""Run a plan resumably: what is done is reused, an interrupted training resumes.

When is a run done?

- ``train`` and ``train-segmenter``: its folder has ``best/`` and ``summary.json`` (what :func:`geomprompt.training.loop.fit`
  leaves at the end). With ``last/trainer_state.pt`` but no summary it was interrupted and resumes
  (``resume=True``); a folder with neither (stopped before its first checkpoint) starts over.
- ``eval``: its result JSON exists.
- ``sweep``: its ``sweep.json`` exists; otherwise it runs and reuses the cells it already has.
- ``alternatives``: its ``alternatives.json`` exists.
- ``report``: ``tables.md`` is newer than every result and nothing ran this time.

A finished run made with other settings than the plan's (its ``config.yaml`` /
``.config.yaml``) is an error, raised before anything runs, never reused silently. Runs that
need a flag that was not given, or a run that was skipped, are skipped with a message. The runs
are the jobs of :func:`geomprompt.jobs.run_jobs`: in this process one after the other (``jobs=1``),
on up to ``jobs`` worker processes, or as submitit jobs on SLURM (:mod:`geomprompt.cluster`),
each as soon as the runs it needs are done; the report is written last, in this process. A run
that fails is reported with its error and every run that needs it is skipped. The library functions are called in the process that runs the job
(``train_prompt``, ``run_eval``, ``run_sweep_config``, ``write_report``); training on several
processes (``nproc_per_node > 1``) runs ``torchrun`` as a child process.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from geomprompt.cluster.options import ClusterConfig
from geomprompt.jobs import Execution, Job, Outcome, run_jobs
from geomprompt.reproduce.plan import Plan, Run

__all__ = ["IGNORED_FIELDS", "RunCall", "config_path", "run_command", "run_plan", "run_state"]

#: Fields that may differ between a finished run and the plan: where and how fast it runs, and
#: whether it was allowed to replace an earlier result.
IGNORED_FIELDS = frozenset(
    {"device", "workers", "progress", "log_every", "checkpoint_every", "force"}
)


def config_path(run: Run) -> Path | None:
    """Where a run's resolved config is written (by the command itself)."""
    if run.kind in ("train", "train-segmenter", "sweep", "alternatives"):
        return run.path / "config.yaml"
    if run.kind == "eval":
        return run.path.with_suffix(".config.yaml")
    return None


def _differences(run: Run) -> list[str]:
    """Fields whose value in the run's written config differs from the plan's."""
    from geomprompt.config import config_differences

    path = config_path(run)
    if path is None:
        return []
    return config_differences(path, run.config, sorted(IGNORED_FIELDS), now="in the plan")


def run_state(run: Run) -> str:
    """``done``, ``resume`` (interrupted training), ``restart`` (a training folder without a
    checkpoint) or ``new``."""
    if run.kind in ("train", "train-segmenter"):
        if (run.path / "best").is_dir() and (run.path / "summary.json").is_file():
            return "done"
        from geomprompt.training.checkpoint import last_checkpoint

        if last_checkpoint(run.path) is not None:
            return "resume"
        if run.path.is_dir() and any(run.path.iterdir()):
            return "restart"
        return "new"
    if run.kind == "eval":
        return "done" if run.path.is_file() else "new"
    if run.kind == "sweep":
        return "done" if (run.path / "sweep.json").is_file() else "new"
    if run.kind == "alternatives":
        return "done" if (run.path / "alternatives.json").is_file() else "new"
    return "new"


def _report_results(run: Run) -> list[Path]:
    return [Path(p) for p in run.config.results if Path(p).exists()]


def _report_done(run: Run) -> bool:
    tables = run.path / "tables.md"
    if not tables.is_file():
        return False
    newest = max(
        (f.stat().st_mtime for p in _report_results(run) for f in p.rglob("*.json")), default=0.0
    )
    return tables.stat().st_mtime >= newest


def run_command(kind: str, cfg: Any, state: str = "new", nproc_per_node: int = 1) -> Any:
    """Run one command's config in this process and return what it returns.

    Args:
        kind: ``train-segmenter``, ``train``, ``eval``, ``sweep`` or ``alternatives``.
        cfg: the command's config dataclass.
        state: a training's :func:`run_state`: ``resume`` continues from its last checkpoint,
            ``restart`` overwrites what its folder holds, ``new`` (and ``done``) start it.
        nproc_per_node: ``train`` on more than one process runs ``torchrun`` as a child process
            (and returns ``None``).
    """
    resume, force = state == "resume", state == "restart"
    if kind == "train" and nproc_per_node > 1:
        from geomprompt.config import to_flags

        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
        cmd += [f"--nproc_per_node={nproc_per_node}", "-m", "geomprompt", "train", *to_flags(cfg)]
        cmd += ["--resume"] if resume else (["--force"] if force else [])
        subprocess.run(cmd, check=True)
        return None
    if kind in ("train-segmenter", "train"):
        from geomprompt.training.cli import train_prompt, train_segmenter

        train = train_segmenter if kind == "train-segmenter" else train_prompt
        return train(cfg, resume=resume, force=force)
    from geomprompt.evaluation.cli import run_eval, run_sweep_config

    if kind == "eval":
        return run_eval(cfg)
    if kind == "sweep":
        return run_sweep_config(cfg)
    if kind == "alternatives":
        from geomprompt.evaluation.alternatives import run_alternatives

        return run_alternatives(cfg)
    raise ValueError(
        f"unknown command kind {kind!r}: train-segmenter, train, eval, sweep or alternatives"
    )


#: Start order among ready runs on worker processes (stable: plan order within a kind).
_START_ORDER = {"train-segmenter": 0, "train": 0, "sweep": 1, "eval": 2, "alternatives": 3}

#: ``fn(run, state)`` replacing how a kind of run runs (for tests and demos).
Override = Callable[[Run, str], Any]


@dataclass(frozen=True)
class RunCall:
    """One run of a plan as a job: the run, the processes per training, and the torch threads
    of the process running it (0: as they are)."""

    run: Run
    nproc_per_node: int = 1
    threads: int = 0


def execute(call: RunCall, override: Override | None = None) -> None:
    """Run ``call.run`` (a job of :func:`run_plan`) and check that it left a finished output.

    Its :func:`run_state` is read when it starts, so a job requeued after a preemption (or
    started again by a rerun) resumes a training from its last checkpoint."""
    run = call.run
    if call.threads:
        import torch

        torch.set_num_threads(call.threads)
    state = run_state(run)
    if state == "done":  # requeued after it had finished
        return
    if override is not None:
        override(run, state)
    else:
        run_command(run.kind, run.config, state, call.nproc_per_node)
    rank = int(os.environ.get("RANK", "0"))  # the other ranks of a training may end first
    if rank == 0 and run_state(run) != "done":
        raise RuntimeError(f"{run.name} ran but left no finished output in {run.path}")


def _job(run: Run, plan: Plan, threads: int, executors: dict[str, Override]) -> Job:
    """``run`` as a job: reused when its output is finished, refused when that output was made
    with other settings, skipped when it needs a flag that was not given."""
    if not run.runnable:
        return Job(run.name, execute, needs=run.needs, skip=f"needs {' '.join(run.missing)}")
    state = run_state(run)
    different = [] if state == "restart" else _differences(run)  # nothing to lose there
    if different:
        raise ValueError(
            f"{run.path} was made with other settings than this plan's ("
            + "; ".join(different)
            + "): pass another --out, or remove it to redo it"
        )
    call = RunCall(run, plan.nproc_per_node, threads)
    what = {"resume": "resuming", "restart": "starting over"}.get(state, "running")
    return Job(
        run.name,
        execute,
        (call, executors.get(run.kind)),
        run.needs,
        finished=str(run.path) if state == "done" else "",
        note=f"{what}: {run.command(plan.nproc_per_node)}",
        distributed=run.kind in ("train", "train-segmenter"),
    )


def write_plan_report(run: Run, override: Override | None = None) -> dict[str, Path]:
    """Write the report of a ``report`` run; returns what it wrote (empty: no results)."""
    if override is not None:
        return override(run, "new") or {}
    from geomprompt.reports import write_report
    from geomprompt.reports.tables import load_results

    results = load_results(_report_results(run))
    if not results:
        return {}
    cfg = run.config
    return write_report(results, cfg.out, cfg.metric, cfg.high_severity, cfg.segmenter, cfg.rows)


def _report_job(run: Run, ran_any: bool, executors: dict[str, Override]) -> Job:
    """The report as a job: reused when its tables are up to date and nothing ran this time,
    skipped when there are no results yet."""
    finished = str(run.path / "tables.md") if not ran_any and _report_done(run) else ""
    skip = "" if finished or _report_results(run) else "no results"
    return Job(run.name, write_plan_report, (run, executors.get("report")), (), skip, finished)


def _status(outcome: Outcome) -> str:
    """``done`` (already), ``ran``, ``skipped: <why>`` or ``failed: <why>``, as
    :func:`run_plan` says it."""
    if outcome.status in ("skipped", "failed"):
        return f"{outcome.status}: {outcome.why}"
    return "done" if outcome.status == "reused" else "ran"


def _write_report(
    run: Run, ran_any: bool, execution: Execution, executors: dict[str, Override]
) -> str:
    """Run the ``report`` run in this process; returns its :func:`run_plan` status."""
    here = dataclasses.replace(execution, executor=None)
    outcome = run_jobs([_report_job(run, ran_any, executors)], here)[run.name]
    if outcome.status != "ran":
        return _status(outcome)
    execution.say(run.name, f"wrote {', '.join(outcome.result) or 'nothing'}")
    return "ran" if outcome.result else "skipped: no results"


def run_plan(
    plan: Plan,
    *,
    jobs: int = 1,
    log: Callable[[str], None] = print,
    executors: dict[str, Override] | None = None,
    cluster: ClusterConfig | None = None,
) -> dict[str, str]:
    """Run what of ``plan`` is not done yet and write the report at the end.

    Args:
        plan: the plan.
        jobs: runs at a time on this machine: 1 runs them in this process, one after the
            other, in plan order; N runs up to N at once on worker processes (or submitit-local
            jobs), each with ``cores // N`` torch threads, each run as soon as the runs it
            needs are done (trainings first, then sweeps, then evaluations, in plan order
            within each).
        log: where progress lines go.
        executors: ``kind -> fn(run, state)`` replacing how a kind runs (for tests and demos;
            module-level functions when the runs leave this process).
        cluster: where the runs run (:class:`geomprompt.cluster.options.ClusterConfig`;
            default: this machine). Checked, with what its executor needs here, before any run
            starts. Each submitted run has its folder under ``OUT/jobs/``.

    Returns:
        Run name -> ``done`` (already), ``ran``, ``skipped: <why>`` or ``failed: <why>``, in
        plan order.
    """
    from geomprompt import runtime
    from geomprompt.cluster.executors import plan_executor
    from geomprompt.cluster.status import write_outcomes, write_plan_index

    if jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {jobs}")
    cluster = cluster or ClusterConfig()
    if cluster.executor != "local" and plan.nproc_per_node > 1:
        raise ValueError(
            f"--nproc-per-node {plan.nproc_per_node} runs torchrun on this machine; with "
            f"--executor {cluster.executor} give the GPUs of a training as --gpus-per-run"
        )
    say = Execution(log=log, prefix="reproduce").say
    executors = dict(executors or {})
    with plan_executor(cluster, plan.out / "jobs", jobs, say) as executor:
        plan.out.mkdir(parents=True, exist_ok=True)
        (plan.out / "plan.sh").write_text(plan.script())
        parallel = jobs > 1 or cluster.executor != "local"
        threads = (
            max(1, runtime.cpu_cores() // jobs) if parallel and cluster.executor == "local" else 0
        )
        work = [_job(r, plan, threads, executors) for r in plan.runs if r.kind != "report"]
        if parallel:  # the long runs first keeps every process busy to the end
            kinds = {r.name: r.kind for r in plan.runs}
            work.sort(key=lambda job: _START_ORDER[kinds[job.key]])
        write_plan_index(plan, cluster.executor)
        execution = Execution(log=log, prefix="reproduce", executor=executor)
        outcomes = run_jobs(work, execution)
    write_outcomes(plan.out, outcomes)
    status = {key: _status(o) for key, o in outcomes.items()}
    ran_any = "ran" in status.values()
    for run in plan.runs:
        if run.kind == "report":
            status[run.name] = _write_report(run, ran_any, execution, executors)
    return {run.name: status[run.name] for run in plan.runs}

"""``geomprompt reproduce --status OUT``: what became of each run of a plan.

:func:`write_plan_index` (``OUT/jobs/plan.json``: the runs, what each needs, the command of
each) is written before the plan runs, :func:`write_outcomes` (``OUT/jobs/outcomes.json``) when
it ends; a submitted run's folder (:func:`geomprompt.cluster.executors.job_folder`) has
``submitted.json`` and submitit's result file once it ends. :func:`plan_status` reads them (and,
for SLURM jobs without a result yet, asks ``sacct``): each run is ``waiting`` (not submitted:
the runs it needs have not finished), ``queued``, ``running``, ``finished``, ``failed`` (with the
last lines of its log and the command that reruns it) or ``skipped``, and says how many times
it was requeued.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geomprompt.cluster.executors import job_folder, requeues
from geomprompt.jobs import Outcome

__all__ = ["RunStatus", "format_status", "plan_status", "write_outcomes", "write_plan_index"]

#: ``sacct`` states -> what ``--status`` says (the rest, FAILED, TIMEOUT, ..., are ``failed``).
_SLURM = {
    "PENDING": "queued", "REQUEUED": "queued", "PREEMPTED": "queued", "SUSPENDED": "queued",
    "CONFIGURING": "running", "RUNNING": "running", "COMPLETING": "running",
    "COMPLETED": "finished",
}  # fmt: skip


@dataclass
class RunStatus:
    """One run's line of ``--status``."""

    name: str
    state: str
    job_id: str = ""
    requeues: int = 0
    why: str = ""
    log: list[str] = field(default_factory=list)
    rerun: str = ""


def write_plan_index(plan: Any, executor: str) -> Path:
    """``OUT/jobs/plan.json``: the plan's runs in order, what each needs and its command."""
    from geomprompt.utils import write_json

    runs = [
        {"name": r.name, "needs": list(r.needs), "command": r.command(plan.nproc_per_node)}
        for r in plan.runs
    ]
    path = Path(plan.out) / "jobs" / "plan.json"
    write_json(path, {"executor": executor, "runs": runs})
    return path


def write_outcomes(out: str | os.PathLike, outcomes: dict[str, Outcome]) -> Path:
    """``OUT/jobs/outcomes.json``: what became of each job when the plan ended."""
    from geomprompt.utils import write_json

    path = Path(out) / "jobs" / "outcomes.json"
    write_json(path, {k: {"status": o.status, "why": o.why} for k, o in outcomes.items()})
    return path


def _read(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _tail(path: Path, n: int = 8) -> list[str]:
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError:
        return []
    return [line for line in lines if line.strip()][-n:]


def _alive(pid: str) -> bool:
    try:
        os.kill(int(pid), 0)
    except (OSError, ValueError):
        return False
    return True


def _submitted_state(folder: Path, record: dict[str, Any]) -> tuple[str, str]:
    """``(state, why)`` of a submitted job: from its result file, else SLURM or its process."""
    job_id = str(record["job_id"])
    result = folder / f"{job_id}_0_result.pkl"
    if result.is_file():
        import pickle

        try:
            with result.open("rb") as f:
                kind, value = pickle.load(f)
        except Exception as error:  # a result written by another submitit: say so, go on
            return "failed", f"unreadable result {result}: {error}"
        if kind == "success":
            return "finished", ""
        lines = [line for line in str(value).splitlines() if line.strip()]
        return "failed", lines[-1] if lines else "the job raised an error"
    if record.get("executor") == "SlurmExecutor":
        import submitit

        state = submitit.SlurmJob(folder=folder, job_id=job_id).state.upper().split()[0]
        said = _SLURM.get(state, "failed")
        if said == "finished":
            return "failed", "SLURM says COMPLETED but the job left no result"
        return said, "" if said != "failed" else f"SLURM state {state}"
    if _alive(job_id):
        return "running", ""
    return "failed", "its process ended without a result"


def plan_status(out: str | os.PathLike) -> list[RunStatus]:
    """What became of each run of the plan in ``out`` (see the module docstring).

    Raises:
        ValueError: ``out`` holds no plan (``OUT/jobs/plan.json``).
    """
    root = Path(out) / "jobs"
    index = _read(root / "plan.json")
    if not isinstance(index, dict):
        raise ValueError(
            f"--status {out}: no plan there ({root / 'plan.json'} is missing); give the --out "
            "of a `geomprompt reproduce` run"
        )
    ended = _read(root / "outcomes.json") or {}
    ended_at = (root / "outcomes.json").stat().st_mtime if ended else 0.0
    rows = []
    for run in index["runs"]:
        name = run["name"]
        folder = job_folder(root, name)
        row = RunStatus(name, "waiting", rerun=run["command"])
        record = _read(folder / "submitted.json")
        outcome = ended.get(name)
        live = isinstance(record, dict) and (
            outcome is None or (folder / "submitted.json").stat().st_mtime > ended_at
        )
        if isinstance(record, dict):
            row.job_id = str(record["job_id"])
            row.requeues = requeues(folder, row.job_id)
        if live:
            row.state, row.why = _submitted_state(folder, record)
        elif outcome is not None:
            status = outcome["status"]
            row.state = {"ran": "finished", "reused": "finished"}.get(status, status)
            row.why = outcome["why"]
        if row.state == "failed" and row.job_id:
            err = folder / f"{row.job_id}_0_log.err"
            row.log = _tail(err) or _tail(folder / f"{row.job_id}_0_log.out")
        rows.append(row)
    return rows


def format_status(rows: list[RunStatus]) -> str:
    """The ``--status`` table: one line per run, then the log and rerun command of failures."""
    width = max((len(r.name) for r in rows), default=3)
    lines = [f"{'run':{width}s}  {'state':9s}  {'job':>10s}  requeued"]
    for r in rows:
        requeued = f"{r.requeues} time{'s' if r.requeues != 1 else ''}" if r.requeues else "-"
        lines.append(f"{r.name:{width}s}  {r.state:9s}  {r.job_id or '-':>10s}  {requeued}")
        if r.state in ("failed", "skipped") and r.why:
            lines.append(f"{'':{width}s}    {r.why}")
        if r.state == "failed":
            lines.extend(f"{'':{width}s}    | {line}" for line in r.log)
            lines.append(f"{'':{width}s}    rerun: {r.rerun} (or the same reproduce command)")
    counts: dict[str, int] = {}
    for r in rows:
        counts[r.state] = counts.get(r.state, 0) + 1
    lines.append(", ".join(f"{n} {state}" for state, n in counts.items()))
    return "\n".join(lines)

"""Run a plan of jobs: in this process one after the other, or on worker processes.

A :class:`Job` is one command of a plan: a picklable call (a module-level function and its
arguments) under a key, with the keys of the jobs whose outputs it reads. :func:`run_jobs` runs
every job once, each as soon as the jobs it needs are done; among ready jobs the one listed
first goes first, so the order of the list is the priority (long jobs early, short ones late,
keeps every process busy to the end). ``geomprompt reproduce`` and ``geomprompt demo`` run their
plans with it.

Before anything runs, each job is settled as one of:

- **skipped**: it says why it cannot run (:attr:`Job.skip`, e.g. a flag that was not given), or
  a job it needs is skipped. Nothing that needs it runs either.
- **reused**: its caller found its outputs finished (:attr:`Job.finished`), or, with
  ``records=FOLDER``, ``FOLDER/<key>.json`` holds the same call and every job it needs is reused
  too; its result is read back from the record. The records of the other jobs are deleted, so a
  record always belongs to a job that finished after the jobs it needs.
- **to run**: the rest. With records, the process that runs a job writes its record
  (atomically) once the call has returned: its function and arguments as JSON, and what it
  returned (results then must be JSON values, and are returned as they read back).

Worker processes are started with ``spawn`` (no state inherited from this process), reused from
job to job, and end when the process that started them is gone (a killed run leaves none
behind writing into the folder its rerun works in).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

__all__ = ["Execution", "Job", "Outcome", "check_jobs", "job_call", "record_path", "run_jobs"]


@dataclass(frozen=True)
class Job:
    """``fn(*args)`` under ``key``, started once every job in ``needs`` is done.

    Attributes:
        key: unique within the plan.
        fn: importable by name (a module-level function), to run in a worker process.
        args: its arguments (picklable; JSON-like data or dataclasses when records are kept).
        needs: keys of the jobs whose outputs it reads.
        skip: why it cannot run (``"needs --metric3d-onnx"``); empty when it can.
        finished: where its finished outputs are, when the caller found them there: the job is
            reused without being called (whatever its needs do).
        note: what the log says when it starts (default ``running``).
    """

    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    needs: tuple[str, ...] = ()
    skip: str = ""
    finished: str = ""
    note: str = ""


@dataclass(frozen=True)
class Outcome:
    """What became of one job: ``ran``, ``reused`` or ``skipped`` (``why``), with its result
    (what ``fn`` returned, or what its record holds) and the seconds it ran."""

    status: Literal["ran", "reused", "skipped"]
    result: Any = None
    why: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class Execution:
    """How :func:`run_jobs` runs a plan.

    Attributes:
        processes: 0 runs the jobs in this process, one after the other, in the order one worker
            would take them; N runs them on up to N worker processes (at most one per job).
        records: a folder of job records (see the module docstring); ``None`` keeps none.
        log: where the progress lines go.
        prefix: the tag of those lines (``[jobs] KEY: reused ...``).
    """

    processes: int = 0
    records: str | os.PathLike | None = None
    log: Callable[[str], None] = print
    prefix: str = "jobs"

    def say(self, key: str, what: str) -> None:
        self.log(f"[{self.prefix}] {key}: {what}")


def check_jobs(jobs: Sequence[Job]) -> None:
    """Unique keys, known needs, no cycle (a ValueError naming the culprit otherwise)."""
    keys = [j.key for j in jobs]
    duplicates = sorted({k for k in keys if keys.count(k) > 1})
    if duplicates:
        raise ValueError(f"jobs listed twice: {duplicates}")
    known = set(keys)
    for job in jobs:
        unknown = [n for n in job.needs if n not in known]
        if unknown:
            raise ValueError(f"job {job.key} needs {unknown}, which are not jobs")
    done: set[str] = set()
    pending = list(jobs)
    while pending:
        ready = [j for j in pending if all(n in done for n in j.needs)]
        if not ready:
            raise ValueError(f"jobs that wait on each other: {[j.key for j in pending]}")
        done |= {j.key for j in ready}
        pending = [j for j in pending if j.key not in done]


# ---------------------------------------------------------------------------- records
def _plain(value: Any) -> Any:
    """``value`` as JSON data: dataclasses as their type name and fields, paths as text."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return {"type": type(value).__qualname__, **fields}
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if value is None or isinstance(value, str | int | float | bool):
        return value
    return repr(value)


def job_call(job: Job) -> dict[str, Any]:
    """What a record says about a job's call: its function and its arguments, as JSON data."""
    return {"fn": f"{job.fn.__module__}.{job.fn.__qualname__}", "args": _plain(job.args)}


def record_path(records: str | os.PathLike, key: str) -> Path:
    """The record of job ``key`` in the folder ``records``."""
    return Path(records) / (key.replace("/", "__").replace(":", "--") + ".json")


def _read_record(records: Path, job: Job) -> dict[str, Any] | None:
    """The job's record when it holds the job's call, else ``None``."""
    try:
        record = json.loads(record_path(records, job.key).read_text())
    except (OSError, ValueError):
        return None
    same = isinstance(record, dict) and record.get("call") == job_call(job)
    return record if same else None


def _call_and_record(record: str, call: dict[str, Any], fn: Callable[..., Any], args: tuple):
    """``fn(*args)``, then its record (in the process that ran it); returns the result as it
    reads back from the record."""
    from geomprompt.utils import write_json

    value = json.loads(json.dumps(fn(*args)))
    write_json(record, {"call": call, "result": value})
    return value


# --------------------------------------------------------------------------- settling
def _settle(jobs: Sequence[Job], execution: Execution) -> dict[str, Outcome]:
    """The skipped and the reused jobs (see the module docstring), logged in list order; the
    records of every other job are deleted."""
    by_key = {j.key: j for j in jobs}
    records = Path(execution.records) if execution.records is not None else None
    settled: dict[str, Outcome | None] = {}

    def settle(job: Job) -> Outcome | None:
        if job.key in settled:
            return settled[job.key]
        needs = {n: settle(by_key[n]) for n in job.needs}
        skipped = [n for n, o in needs.items() if o is not None and o.status == "skipped"]
        record = _read_record(records, job) if records is not None else None
        outcome = None
        if job.skip or skipped:
            outcome = Outcome("skipped", why=job.skip or f"needs {', '.join(skipped)}")
        elif job.finished:
            outcome = Outcome("reused", why=job.finished)
        elif record is not None and all(o is not None for o in needs.values()):
            outcome = Outcome("reused", record["result"], str(record_path(records, job.key)))
        settled[job.key] = outcome
        return outcome

    out: dict[str, Outcome] = {}
    for job in jobs:
        outcome = settle(job)
        if outcome is None:
            if records is not None:
                record_path(records, job.key).unlink(missing_ok=True)
        elif outcome.status == "skipped":
            execution.say(job.key, f"skipped, {outcome.why}")
            out[job.key] = outcome
        else:
            execution.say(job.key, f"reused (finished in an earlier run; {outcome.why})")
            out[job.key] = outcome
    return out


# ---------------------------------------------------------------------------- running
def _call(job: Job, execution: Execution) -> tuple[Callable[..., Any], tuple]:
    """What runs the job: its own call, or its call that also writes its record."""
    if execution.records is None:
        return job.fn, job.args
    record = str(record_path(execution.records, job.key))
    return _call_and_record, (record, job_call(job), job.fn, job.args)


def _ready(pending: list[Job], outcomes: dict[str, Outcome]) -> list[Job]:
    return [j for j in pending if all(n in outcomes for n in j.needs)]


def _ran(job: Job, result: Any, start: float, execution: Execution) -> Outcome:
    seconds = time.time() - start
    execution.say(job.key, f"finished in {seconds:.0f} s")
    return Outcome("ran", result, seconds=seconds)


def _run_here(pending: list[Job], outcomes: dict[str, Outcome], execution: Execution) -> None:
    """Run ``pending`` in this process, the first ready job first."""
    while pending:
        job = _ready(pending, outcomes)[0]
        pending.remove(job)
        execution.say(job.key, job.note or "running")
        start = time.time()
        fn, args = _call(job, execution)
        outcomes[job.key] = _ran(job, fn(*args), start, execution)


def _exit_with(parent: int, every_s: float = 1.0) -> None:
    """Worker initializer: end this worker when the process that started the jobs is gone.

    A killed run (SIGKILL, a closed terminal) must not leave its workers computing on: they
    would hold the cores and write into the folder its rerun works in. The pool only notices a
    dead parent between jobs, so a daemon thread checks the parent every ``every_s`` seconds
    and ends the worker at once (``os._exit``: its partial outputs are what a kill leaves)."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(every_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def _run_on_pool(pending: list[Job], outcomes: dict[str, Outcome], execution: Execution) -> None:
    """Run ``pending`` on worker processes, each job as soon as its needs are done. A job's
    exception is raised once the jobs already running have finished."""
    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    n = max(1, min(execution.processes, len(pending)))
    execution.log(f"[{execution.prefix}] running {len(pending)} jobs on {n} worker processes")
    running: dict[Any, tuple[Job, float]] = {}
    context = mp.get_context("spawn")
    with ProcessPoolExecutor(n, context, initializer=_exit_with, initargs=(os.getpid(),)) as pool:
        while pending or running:
            for job in _ready(pending, outcomes)[: n - len(running)]:
                pending.remove(job)
                execution.say(job.key, job.note or "running")
                fn, args = _call(job, execution)
                running[pool.submit(fn, *args)] = (job, time.time())
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                job, start = running.pop(future)
                try:
                    outcomes[job.key] = _ran(job, future.result(), start, execution)
                except BaseException:
                    pending.clear()  # start nothing more; the with block waits for the rest
                    raise


def run_jobs(jobs: Sequence[Job], execution: Execution | None = None) -> dict[str, Outcome]:
    """Run every job of ``jobs`` (in priority order) that is not skipped or reused, each after
    the jobs it needs; returns key -> :class:`Outcome`, in the order of ``jobs``.

    An exception in a job is raised here (on worker processes: once the jobs already running
    have finished); the jobs that finished before it keep their records.
    """
    execution = execution or Execution()
    check_jobs(jobs)
    outcomes = _settle(jobs, execution)
    pending = [j for j in jobs if j.key not in outcomes]
    if execution.processes <= 0:
        _run_here(pending, outcomes, execution)
    elif pending:
        _run_on_pool(pending, outcomes, execution)
    return {j.key: outcomes[j.key] for j in jobs}

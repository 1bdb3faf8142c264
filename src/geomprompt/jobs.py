"""A plan of jobs as a graph: what each job needs, what is settled before anything runs, and the
order in which the rest are handed to an executor.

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

The rest are handed to an :class:`Executor` (:class:`InProcess`, or from
:mod:`geomprompt.cluster.executors`: ``spawn`` worker processes, submitit's local or SLURM
executors), each once every job it needs has finished: the order comes from here, where the jobs run from the executor. A job that fails
marks every job that needs it skipped, with the reason.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol

__all__ = [
    "Execution", "Executor", "Handle", "InProcess", "Job", "JobError", "Outcome", "check_jobs",
    "job_call", "ready",
    "record_path", "run_jobs",
]  # fmt: skip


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
        distributed: it may run as the ranks of one DDP training (on SLURM: one task per GPU
            of ``--gpus-per-run`` on each of ``--nodes-per-run`` nodes); else one process.
    """

    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    needs: tuple[str, ...] = ()
    skip: str = ""
    finished: str = ""
    note: str = ""
    distributed: bool = False


@dataclass(frozen=True)
class Outcome:
    """What became of one job: ``ran``, ``reused``, ``skipped`` or ``failed`` (``why``), with
    its result (what ``fn`` returned, or what its record holds) and the seconds it ran."""

    status: Literal["ran", "reused", "skipped", "failed"]
    result: Any = None
    why: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class Execution:
    """How :func:`run_jobs` runs a plan.

    Attributes:
        records: a folder of job records (see the module docstring); ``None`` keeps none.
        log: where the progress lines go.
        prefix: the tag of those lines (``[jobs] KEY: reused ...``).
        executor: where the jobs run: ``None`` in this process, one after the other, in the
            order one worker would take them (:class:`InProcess`); else worker processes or
            submitit's executors (:mod:`geomprompt.cluster.executors`).
    """

    records: str | os.PathLike | None = None
    log: Callable[[str], None] = print
    prefix: str = "jobs"
    executor: Executor | None = None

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
    if int(os.environ.get("RANK", "0")) == 0:  # one record for the ranks of one training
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
class JobError(RuntimeError):
    """A job failed where it ran; the message says how (its error's last line, its log)."""


class Handle(Protocol):
    """A submitted job: ``done()`` without blocking, then ``result()`` (raises its error)."""

    def done(self) -> bool: ...

    def result(self) -> Any: ...


class Executor(Protocol):
    """Where jobs run (:class:`InProcess`, :mod:`geomprompt.cluster.executors`): at most
    ``slots`` at once."""

    slots: int

    def submit(self, job: Job, fn: Callable[..., Any], args: tuple) -> Handle: ...

    def wait(self, handles: Sequence[Handle]) -> None:
        """Return once one of ``handles`` is done."""
        ...


class _Finished:
    """A job run at once in this process: its result, or the error it raised."""

    def __init__(self, fn: Callable[..., Any], args: tuple) -> None:
        self._error: Exception | None = None
        try:
            self._value = fn(*args)
        except Exception as error:  # handed to _finish, which marks the job failed
            self._error = error

    def done(self) -> bool:
        return True

    def result(self) -> Any:
        if self._error is not None:
            raise self._error
        return self._value


class InProcess:
    """Each job in this process, when it is submitted."""

    slots = 1

    def submit(self, job: Job, fn: Callable[..., Any], args: tuple) -> Handle:
        return _Finished(fn, args)

    def wait(self, handles: Sequence[Handle]) -> None:
        return None


def _call(job: Job, execution: Execution) -> tuple[Callable[..., Any], tuple]:
    """What runs the job: its own call, or its call that also writes its record."""
    if execution.records is None:
        return job.fn, job.args
    record = str(record_path(execution.records, job.key))
    return _call_and_record, (record, job_call(job), job.fn, job.args)


def ready(pending: Sequence[Job], outcomes: dict[str, Outcome]) -> list[Job]:
    """The jobs of ``pending`` whose needs have all run or been reused, in list order."""
    return [j for j in pending if all(n in outcomes for n in j.needs)]


def _blocked(pending: list[Job], outcomes: dict[str, Outcome], execution: Execution) -> None:
    """Settle as skipped every pending job that needs a failed or skipped job."""
    changed = True
    while changed:
        changed = False
        for job in list(pending):
            lost = [n for n in job.needs if outcomes.get(n, _RAN).status in ("failed", "skipped")]
            if lost:
                why = ", ".join(f"{n} ({outcomes[n].status})" for n in lost)
                outcomes[job.key] = Outcome("skipped", why=f"needs {why}")
                execution.say(job.key, f"skipped, {outcomes[job.key].why}")
                pending.remove(job)
                changed = True


_RAN = Outcome("ran")


def _finish(job: Job, handle: Handle, start: float, execution: Execution) -> Outcome:
    """The outcome of a finished job: ``ran`` with its result, or ``failed`` with its error."""
    seconds = time.time() - start
    try:
        result = handle.result()
    except JobError as error:  # told by the executor (the job's error in another process)
        why = str(error)
        execution.say(job.key, f"failed after {seconds:.0f} s: {why}")
        return Outcome("failed", why=why, seconds=seconds)
    except Exception as error:  # the job's own error: its dependents are skipped
        lines = [line for line in str(error).strip().splitlines() if line.strip()]
        why = f"{type(error).__name__}: {lines[-1] if lines else ''}".strip()
        execution.say(job.key, f"failed after {seconds:.0f} s: {why}")
        return Outcome("failed", why=why, seconds=seconds)
    execution.say(job.key, f"finished in {seconds:.0f} s")
    return Outcome("ran", result, seconds=seconds)


def _run(
    pending: list[Job], outcomes: dict[str, Outcome], execution: Execution, executor: Executor
) -> None:
    """Submit each job of ``pending`` once every job it needs has finished (the first ready
    job first, at most ``executor.slots`` at once) and collect what becomes of it."""
    running: dict[str, tuple[Job, Handle, float]] = {}
    while pending or running:
        for job in ready(pending, outcomes)[: max(0, executor.slots - len(running))]:
            pending.remove(job)
            execution.say(job.key, job.note or "running")
            fn, args = _call(job, execution)
            running[job.key] = (job, executor.submit(job, fn, args), time.time())
        if not running:
            break  # nothing left can start: every pending job needs a skipped one
        executor.wait([handle for _, handle, _ in running.values()])
        for key in [k for k, (_, handle, _) in running.items() if handle.done()]:
            job, handle, start = running.pop(key)
            outcomes[key] = _finish(job, handle, start, execution)
        _blocked(pending, outcomes, execution)


def run_jobs(jobs: Sequence[Job], execution: Execution | None = None) -> dict[str, Outcome]:
    """Run every job of ``jobs`` (in priority order) that is not skipped or reused, each after
    the jobs it needs; returns key -> :class:`Outcome`, in the order of ``jobs``.

    A job that raises is ``failed`` (its error's last line in ``why``) and every job that needs
    it ``skipped``; the other jobs run on. The jobs that finished keep their records.
    """
    execution = execution or Execution()
    check_jobs(jobs)
    outcomes = _settle(jobs, execution)
    pending = [j for j in jobs if j.key not in outcomes]
    if pending:
        executor = execution.executor or InProcess()
        describe = getattr(executor, "describe", None)
        if describe is not None:
            execution.log(f"[{execution.prefix}] {describe(len(pending))}")
        _run(pending, outcomes, execution, executor)
    return {j.key: outcomes[j.key] for j in jobs}

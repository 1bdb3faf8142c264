"""Jobs with dependencies, run on a pool of worker processes (or one after the other).

A :class:`Job` is a picklable call (a module-level function and its arguments) with a key and
the keys of the jobs it needs. :func:`run_jobs` starts every job as soon as what it needs is done;
among ready jobs, the one listed first goes first, so the order of the list is the priority (put
long jobs early and short ones late to keep every process busy to the end). The pool's processes
are started with ``spawn`` (no state inherited from the parent) and reused from job to job.

With ``records=FOLDER`` a run is resumable: the process that runs a job writes
``FOLDER/<key>.json`` (atomically) once the job's call has returned, holding the call (its
function and arguments, as JSON) and what it returned. A later run with the same folder reuses
a job, without calling it, when its record holds the same call and every job it needs is reused
too; its result is read back from the record and the log says so. The records of the other
jobs are deleted before anything runs, so a record always belongs to a job that finished after
the jobs it needs. Results then must be JSON values (and are returned as they read back).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["Job", "check_jobs", "job_call", "record_path", "run_jobs"]


@dataclass(frozen=True)
class Job:
    """``fn(*args)`` under ``key``, started once every job in ``needs`` is done.

    ``fn`` must be importable by name (a module-level function) to run in a worker process.
    """

    key: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    needs: tuple[str, ...] = ()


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


def _call_and_record(record: str, call: dict[str, Any], fn: Callable[..., Any], args: tuple):
    """``fn(*args)``, then its record (in the process that ran it); returns the result as it
    reads back from the record."""
    from geomprompt.utils import write_json

    value = json.loads(json.dumps(fn(*args)))
    write_json(record, {"call": call, "result": value})
    return value


def _reusable(jobs: Sequence[Job], records: Path, log: Callable[[str], None]) -> dict[str, Any]:
    """The results of the jobs the records let us reuse; deletes the other jobs' records."""
    by_key = {j.key: j for j in jobs}
    reused: dict[str, Any] = {}
    decided: dict[str, bool] = {}

    def reusable(job: Job) -> bool:
        if job.key not in decided:
            try:
                record = json.loads(record_path(records, job.key).read_text())
            except (OSError, ValueError):
                record = None
            same = isinstance(record, dict) and record.get("call") == job_call(job)
            decided[job.key] = same and all(reusable(by_key[n]) for n in job.needs)
            if decided[job.key]:
                reused[job.key] = record["result"]
        return decided[job.key]

    for job in jobs:
        record = record_path(records, job.key)
        if reusable(job):
            log(f"[jobs] {job.key}: reused (finished in an earlier run; {record})")
        else:
            record.unlink(missing_ok=True)
    return reused


def _exit_with(parent: int, every_s: float = 1.0) -> None:
    """Worker initializer: end this worker when the process that started the jobs is gone.

    A killed demo (SIGKILL, a closed terminal) must not leave its workers training on: they
    would hold the cores and write into the folder its rerun works in. The pool only notices a
    dead parent between jobs, so a daemon thread checks the parent every ``every_s`` seconds
    and ends the worker at once (``os._exit``: its partial outputs are what a kill leaves)."""
    import threading
    import time

    def watch() -> None:
        while True:
            time.sleep(every_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def run_jobs(
    jobs: Sequence[Job],
    processes: int | None = None,
    sequential: bool = False,
    log: Callable[[str], None] = print,
    records: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Run every job once, each after the jobs it needs; returns key -> what its call returned.

    Args:
        jobs: in priority order.
        processes: worker processes (default: one per core, at most one per job).
        sequential: run the jobs in this process, one after the other, in the order the pool
            would start them with one process.
        log: where the lines saying how many processes run and which jobs are reused go.
        records: a folder of job records: jobs finished by an earlier run with the same
            folder are reused (see the module docstring).

    An exception in a job is raised here once the jobs already running have finished.
    """
    check_jobs(jobs)
    done: dict[str, Any] = {}
    if records is not None:
        done = _reusable(jobs, Path(records), log)
    pending = [j for j in jobs if j.key not in done]

    def call(job: Job) -> tuple[Callable[..., Any], tuple]:
        if records is None:
            return job.fn, job.args
        record = str(record_path(records, job.key))
        return _call_and_record, (record, job_call(job), job.fn, job.args)

    def ready() -> list[Job]:
        return [j for j in pending if all(n in done for n in j.needs)]

    if sequential:
        while pending:
            job = ready()[0]
            pending.remove(job)
            fn, args = call(job)
            done[job.key] = fn(*args)
        return done

    import multiprocessing as mp
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    if not pending:
        return done
    n = max(1, min(processes or os.cpu_count() or 1, len(pending)))
    log(f"[jobs] running {len(pending)} jobs on {n} worker processes")
    running: dict[Any, Job] = {}
    with ProcessPoolExecutor(
        n, mp_context=mp.get_context("spawn"), initializer=_exit_with, initargs=(os.getpid(),)
    ) as pool:
        while pending or running:
            for job in ready()[: n - len(running)]:
                pending.remove(job)
                fn, args = call(job)
                running[pool.submit(fn, *args)] = job
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in finished:
                job = running.pop(future)
                try:
                    done[job.key] = future.result()
                except BaseException:
                    pending.clear()  # start nothing more; the with block waits for the rest
                    raise
    return done

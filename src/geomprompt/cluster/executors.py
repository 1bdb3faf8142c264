"""Where the jobs of a plan run (the :class:`geomprompt.jobs.Executor` of
:func:`geomprompt.jobs.run_jobs`).

- :class:`geomprompt.jobs.InProcess`: one after the other in this process.
- :class:`Pool`: ``concurrent.futures`` worker processes started with ``spawn`` (nothing
  inherited from this process), which end when the process that started them is gone (a killed
  run leaves none behind writing into the folder its rerun works in).
- :class:`Submitit`: submitit's ``SlurmExecutor`` (one sbatch job per run) or its
  ``LocalExecutor`` (the same pickled call in a subprocess of this machine, with the same signal
  handling, to try a plan before a cluster). Each job is a :class:`Task`: submitit calls its
  ``checkpoint`` when SLURM preempts the job or its time runs out (``SIGUSR2``), and requeues
  it; a requeued training resumes from its last checkpoint (the runs read their state when they
  start). A job of several tasks (a training on several GPUs) exports ``MASTER_ADDR``, ``RANK``,
  ``WORLD_SIZE`` and ``LOCAL_RANK`` from SLURM's variables (submitit's
  ``TorchDistributedEnvironment``) and trains with DDP as under ``torchrun``.

A job's submitit files (the sbatch script, the pickled call, ``*_log.out`` / ``*_log.err``) are
in its own folder, :func:`job_folder`, with ``submitted.json`` (its executor and job id) and
``starts`` (a line each time it starts: :func:`requeues`).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from geomprompt.cluster.options import ClusterConfig
from geomprompt.jobs import Handle, InProcess, Job, JobError, job_call

__all__ = [
    "Pool", "Submitit", "Task", "job_folder", "plan_executor", "requeues",
]  # fmt: skip


def job_folder(root: str | os.PathLike, key: str) -> Path:
    """The folder of job ``key``'s submitit files under ``root``."""
    return Path(root) / key.replace("/", "__").replace(":", "--")


# ------------------------------------------------------------------------ this machine
def _exit_with(parent: int, every_s: float = 1.0) -> None:
    """Worker initializer: end this worker when the process that started the jobs is gone.

    The pool only notices a dead parent between jobs, so a daemon thread checks the parent
    every ``every_s`` seconds and ends the worker at once (``os._exit``: its partial outputs
    are what a kill leaves)."""
    import threading

    def watch() -> None:
        while True:
            time.sleep(every_s)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


class Pool:
    """Up to ``processes`` jobs at once on ``spawn`` worker processes, reused from job to job
    and started as jobs need them; ``with Pool(n) as pool:`` waits for the running ones."""

    def __init__(self, processes: int) -> None:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        self.slots = processes
        context = mp.get_context("spawn")
        self._pool = ProcessPoolExecutor(
            processes, context, initializer=_exit_with, initargs=(os.getpid(),)
        )

    def submit(self, job: Job, fn: Callable[..., Any], args: tuple) -> Handle:
        return self._pool.submit(fn, *args)

    def wait(self, handles: Sequence[Handle]) -> None:
        from concurrent.futures import FIRST_COMPLETED, wait

        wait(handles, return_when=FIRST_COMPLETED)  # type: ignore[arg-type]

    def describe(self, jobs: int) -> str:
        return f"running {jobs} jobs on {min(self.slots, jobs)} worker processes"

    def close(self) -> None:
        """Wait for the jobs still running (a job's error never leaves one computing on)."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Pool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------- submitit
def _rank() -> int:
    """This task's rank in its job (``RANK`` once exported; 0 in a job of one task)."""
    return int(os.environ.get("RANK", "0"))


class Task:
    """``fn(*args)`` as a submitit job that is requeued when preempted or out of time.

    Args:
        fn: a module-level function (pickled by submitit).
        args: its arguments.
        starts: the file that gets one line (the job id) each time the job starts: a job that
            started ``n`` times was requeued ``n - 1`` times (by submitit on ``SIGUSR2``, or by
            SLURM itself after a preemption).
    """

    def __init__(self, fn: Callable[..., Any], args: tuple, starts: str) -> None:
        self.fn, self.args, self.starts = fn, args, starts

    def __call__(self) -> Any:
        from submitit import JobEnvironment
        from submitit.helpers import TorchDistributedEnvironment

        env = JobEnvironment()
        if env.global_rank == 0:
            with open(self.starts, "a") as f:
                f.write(f"{env.job_id}\n")
        if env.num_tasks > 1:  # the ranks of one training: DDP as under torchrun
            TorchDistributedEnvironment().export(set_cuda_visible_devices=False, overwrite=True)
        return self.fn(*self.args)

    def checkpoint(self) -> Any:
        """Called by submitit on ``SIGUSR2`` (preemption, time limit): the same call again.
        What it resumes from is what the run saved (a training's last checkpoint)."""
        from submitit.helpers import DelayedSubmission

        return DelayedSubmission(self)


def requeues(folder: str | os.PathLike, job_id: str) -> int:
    """How many times job ``job_id`` (its files in ``folder``) was requeued."""
    try:
        lines = (Path(folder) / "starts").read_text().split()
    except OSError:
        return 0
    return max(0, lines.count(str(job_id)) - 1)


class _Submitted:
    """A submitit job as a :class:`geomprompt.jobs.Handle` (rank 0's result)."""

    def __init__(self, job: Any) -> None:
        self.job = job

    def done(self) -> bool:
        return bool(self.job.done())

    def result(self) -> Any:
        from submitit.core.utils import FailedJobError, UncompletedJobError

        try:
            return self.job.results()[0]
        except FailedJobError as error:  # submitit's text: a message, the trace, a footer
            parts = str(error).split("-" * 22)
            trace = parts[1] if len(parts) > 2 else str(error)
            last = [line for line in trace.splitlines() if line.strip()][-1:]
            raise JobError(f"{''.join(last).strip()} (log: {self.job.paths.stderr})") from None
        except UncompletedJobError:
            raise JobError(
                f"job {self.job.job_id} ended without a result (state {self.job.state}; log: "
                f"{self.job.paths.stderr})"
            ) from None


#: SLURM states of a job that is still queued or running (``sacct``).
_LIVE = frozenset({"PENDING", "RUNNING", "REQUEUED", "CONFIGURING", "COMPLETING", "SUSPENDED"})


class Submitit:
    """Each job submitted to a submitit executor made by ``make(folder)``, in its own folder.

    Args:
        make: ``folder -> submitit executor`` (``SlurmExecutor``, ``LocalExecutor``).
        root: where the jobs' folders go (:func:`job_folder`).
        parameters: ``job -> update_parameters(**...)`` of its executor (resources, name).
        slots: jobs queued or running at once.
        poll_s: the longest wait between looks at the jobs (the first come sooner, doubling
            from 0.1 s, so that short jobs are seen at once and long ones cost few looks).
        say: ``(key, what)`` -> a progress line (:meth:`geomprompt.jobs.Execution.say`).
    """

    def __init__(
        self,
        make: Callable[[Path], Any],
        root: str | os.PathLike,
        parameters: Callable[[Job], dict[str, Any]],
        slots: int,
        poll_s: float = 10.0,
        say: Callable[[str, str], None] = lambda key, what: None,
    ) -> None:
        self.make, self.root, self.parameters = make, Path(root), parameters
        self.slots, self.poll_s, self.say = slots, poll_s, say

    def submit(self, job: Job, fn: Callable[..., Any], args: tuple) -> Handle:
        folder = job_folder(self.root, job.key)
        folder.mkdir(parents=True, exist_ok=True)
        executor = self.make(folder)
        found = self._still_queued(executor, folder, job)
        if found is not None:
            self.say(job.key, f"its job {found.job_id} is still {found.state}: waiting on it")
            return _Submitted(found)
        executor.update_parameters(**self.parameters(job))
        submitted = executor.submit(Task(fn, args, str(folder / "starts")))
        from geomprompt.utils import write_json

        record = {"executor": executor.__class__.__name__, "job_id": str(submitted.job_id)}
        record["tasks"] = submitted.num_tasks
        write_json(folder / "submitted.json", {**record, "call": job_call(job)})
        self.say(job.key, f"submitted as job {submitted.job_id} (logs in {folder})")
        return _Submitted(submitted)

    @staticmethod
    def _still_queued(executor: Any, folder: Path, job: Job) -> Any | None:
        """The SLURM job an earlier submission of the same call left queued or running."""
        try:
            record = json.loads((folder / "submitted.json").read_text())
        except (OSError, ValueError):
            return None
        slurm = executor.__class__.__name__ == "SlurmExecutor"
        if not slurm or record.get("executor") != "SlurmExecutor":
            return None
        if record.get("call") != job_call(job):
            return None
        tasks = range(int(record.get("tasks", 1)))
        found = executor.job_class(folder=folder, job_id=record["job_id"], tasks=tasks)
        if found.paths.result_pickle.exists():  # it ended (SLURM may still say COMPLETING)
            return None
        return found if found.state.upper().split()[0] in _LIVE else None

    def wait(self, handles: Sequence[Handle]) -> None:
        delay = 0.1
        while not any(h.done() for h in handles):
            time.sleep(delay)
            delay = min(self.poll_s, 2 * delay)

    def describe(self, jobs: int) -> str:
        return f"{jobs} jobs to submit, up to {self.slots} at once (their folders in {self.root})"

    def __enter__(self) -> Submitit:
        return self

    def __exit__(self, *exc: object) -> None:
        return None


def _parameters(cluster: ClusterConfig, job: Job) -> dict[str, Any]:
    """The submitit parameters of ``job``: a training on ``--gpus-per-run`` GPUs (one task
    each) of ``--nodes-per-run`` nodes, every other run one task on one GPU (none with
    ``--gpus-per-run 0``)."""
    from geomprompt.cluster.options import slurm_minutes

    tasks = max(1, cluster.gpus_per_run) if job.distributed else 1
    nodes = cluster.nodes_per_run if job.distributed else 1
    gpus = tasks if cluster.gpus_per_run else 0
    name = job.key.replace("/", "-").replace(":", "-")
    if cluster.executor == "submitit-local":
        minutes = slurm_minutes(cluster.time_per_run)
        return {"timeout_min": minutes, "tasks_per_node": tasks, "gpus_per_node": gpus}
    params = {**cluster.slurm_parameters(), "job_name": name, "nodes": nodes}
    params["ntasks_per_node"] = tasks
    if gpus:
        params["gpus_per_node"] = gpus
    return params


def plan_executor(
    cluster: ClusterConfig,
    root: str | os.PathLike,
    jobs: int = 1,
    say: Callable[[str, str], None] = lambda key, what: None,
) -> Any:
    """The executor of ``cluster.executor``, to use as ``with plan_executor(...) as ex:``.

    ``local``: :class:`geomprompt.jobs.InProcess` for ``jobs <= 1``, else a :class:`Pool` of
    ``jobs`` workers. ``submitit-local`` and ``slurm``: :class:`Submitit` with its jobs'
    folders under ``root``, up to ``jobs`` at once on this machine, up to
    ``--slurm-array-parallelism`` on SLURM. Checks first what the executor needs here
    (:func:`geomprompt.cluster.options.check_submission`)."""
    from geomprompt.cluster.options import check_submission

    cluster.check_cluster()
    check_submission(cluster.executor)
    if cluster.executor == "local":
        return Pool(jobs) if jobs > 1 else contextlib.nullcontext(InProcess())
    import submitit

    if cluster.executor == "slurm":
        make: Callable[[Path], Any] = submitit.SlurmExecutor
        slots, poll_s = cluster.slurm_array_parallelism, 10.0
    else:
        make, slots, poll_s = submitit.LocalExecutor, jobs, 1.0
    params = lambda job: _parameters(cluster, job)  # noqa: E731
    return Submitit(make, root, params, slots, poll_s, say)

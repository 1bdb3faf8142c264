"""``geomprompt demo`` killed for real (``SIGKILL``) and run again with the same ``out``.

The full demo takes minutes, so the test runs :func:`geomprompt.demo.run_demo` on a tiny plan
(:data:`TINY`: 12 generated 64x64 scenes, one epoch per training, one segmenter), passed with
``run_demo``'s ``plan`` argument (the demo's own plans are untouched), in a subprocess with
``--sequential`` jobs. It kills the process inside the job after a number of finished jobs drawn
by the test (held by :mod:`holding` at the first file that job writes), runs the same demo
again and checks that the finished jobs are not run again (the log says each one is reused, no
record of theirs is written again and their outputs are untouched), that the other jobs run,
and that ``results.json`` equals that of a demo that was never interrupted (apart from what a
clock measured: :data:`CLOCKED`).
"""

from __future__ import annotations

import json
import os
import random
from pathlib import Path

import pytest

from conftest import FAKE_LATENCY_CODE
from geomprompt.cluster.executors import Pool
from geomprompt.demo import DemoPlan
from geomprompt.demo.plan import build_demo_plan
from geomprompt.demo.run import _jobs, with_routing_jobs
from geomprompt.jobs import Execution, Job, job_call, record_path, run_jobs
from holding import Held, hooks_folder

TINY = DemoPlan(
    n_train=8, n_test=4, size=(64, 64), seg_epochs=1, prompt_epochs=1, recovery_epochs=1,
    batch_size=4, seg_batch_size=4, precision="fp32", alternatives=False,
)  # fmt: skip
SEGMENTERS = ("dformer_tiny",)
SCRIPT = FAKE_LATENCY_CODE + (  # the latency is what a clock measured: not compared below
    "import sys; from geomprompt.demo import DemoPlan, run_demo; "
    f"run_demo(sys.argv[1], plan={TINY!r}, segmenters={SEGMENTERS!r}, sequential=True, "
    "device='cpu')"
)


@pytest.fixture
def draw():
    """A random generator whose seed is in every failure message (``GP_TEST_SEED`` replays)."""
    seed = int(os.environ.get("GP_TEST_SEED", random.randrange(1_000_000)))
    return random.Random(seed), f"GP_TEST_SEED={seed}"


def _demo_jobs(out: Path) -> list[Job]:
    """The demo's jobs for ``out``, in the order ``--sequential`` runs them."""
    demo = build_demo_plan(TINY, out, str(out / "data"), 0, "cpu", SEGMENTERS)
    return with_routing_jobs(
        _jobs(demo, SEGMENTERS), demo, SEGMENTERS, out, str(out / "data_val"), "cpu"
    )


def _outputs(job: Job) -> list[Path]:
    """The files a job writes (a sweep job: the cells of its corruption)."""
    if job.key.endswith("/routing"):
        fit, stream = job.args
        return sorted(p for d in (fit.out, stream.out) for p in Path(d).rglob("*") if p.is_file())
    kind, cfg = job.args
    out = Path(cfg.out)
    if kind == "eval":
        return [out, out.with_suffix(".config.yaml")]
    if kind == "sweep":
        return sorted((out / "cells").glob(f"*__{cfg.corruptions[0]}__*.json"))
    return sorted(p for p in out.rglob("*") if p.is_file())


def _stamps(paths: list[Path]) -> dict[Path, tuple[int, bytes]]:
    return {p: (p.stat().st_mtime_ns, p.read_bytes()) for p in paths}


#: What ``results.json`` holds that was measured with a clock (times, latency ratios).
CLOCKED = {"seconds", "timings", "latency", "health_cost"}


def _without_clocks(value):
    if isinstance(value, dict):
        return {k: _without_clocks(v) for k, v in value.items() if k not in CLOCKED}
    if isinstance(value, list):
        return [_without_clocks(v) for v in value]
    return value


def _comparable(out: Path) -> dict:
    """``results.json`` without what a clock measured, with ``out`` written as ``OUT``."""
    text = (out / "results.json").read_text().replace(str(out), "OUT")
    return _without_clocks(json.loads(text))


@pytest.mark.slow
def test_demo_killed_inside_a_job_reuses_the_finished_ones(draw, tmp_path):
    rng, seed = draw
    jobs = _demo_jobs(tmp_path / "demo")
    k = rng.randint(1, len(jobs) - 1)  # jobs finished when it is killed inside the next one
    why = f"(killed inside job {k + 1} of {len(jobs)}, {jobs[k].key}; {seed})"
    print("the draw:", why)  # shown with a failure: GP_TEST_SEED replays it
    out, ref_out = tmp_path / "demo", tmp_path / "ref"
    hooks = hooks_folder(tmp_path / "hooks")
    ref = Held(["-c", SCRIPT, str(ref_out)], tmp_path / "log.ref", hooks, "jobs")
    runs = [ref]
    try:
        first = Held(["-c", SCRIPT, str(out)], tmp_path / "log.first", hooks, "jobs", k, True)
        runs.append(first)
        held_at = first.kill_when_held()
        finished = [j for j in jobs if record_path(out / "jobs", j.key).is_file()]
        assert [j.key for j in finished] == [j.key for j in jobs[:k]], why
        assert not held_at.startswith(str(out / "jobs")), why  # inside the next job
        before = _stamps([p for j in finished for p in _outputs(j)])
        assert before, why

        second = Held(["-c", SCRIPT, str(out)], tmp_path / "log.second", hooks, "jobs")
        runs.append(second)
        said = second.finish()
        assert "[demo] synth: reused" in said, why
        for job in jobs:
            reused = f"[jobs] {job.key}: reused" in said
            assert reused == (job in finished), f"{job.key} reused: {reused} {why}\n{said}"
        again = second.files_written()  # the records written by the rerun: the jobs it ran
        assert sorted(again) == sorted(record_path(out / "jobs", j.key).name for j in jobs[k:]), why
        assert _stamps(list(before)) == before, f"outputs of finished jobs were touched {why}"

        ref.finish()
        assert _comparable(out) == _comparable(ref_out), why
    finally:
        for run in runs:
            run.close()


def _twice(key: str) -> int:
    return 2 * len(key)


def test_job_records_reuse_only_the_same_call_after_reused_needs(tmp_path):
    """The scheduler part on its own: a changed call reruns that job and everything after it."""
    records = tmp_path / "records"
    jobs = [
        Job("a", _twice, ("a",)),
        Job("b", _twice, ("bb",), needs=("a",)),
        Job("c", _twice, ("ccc",), needs=("b",)),
        Job("d", _twice, ("dddd",)),
    ]
    lines: list[str] = []
    with Pool(2) as pool:
        done = run_jobs(jobs, Execution(records=records, log=lines.append, executor=pool))
    assert {k: o.result for k, o in done.items()} == {"a": 2, "b": 4, "c": 6, "d": 8}
    assert {o.status for o in done.values()} == {"ran"}
    assert sorted(p.name for p in records.iterdir()) == ["a.json", "b.json", "c.json", "d.json"]
    record = json.loads(record_path(records, "b").read_text())
    assert record == {"call": job_call(jobs[1]), "result": 4}  # written by the worker process
    lines.clear()
    changed = [jobs[0], Job("b", _twice, ("xyz!",), needs=("a",)), jobs[2], jobs[3]]
    done = run_jobs(changed, Execution(records=records, log=lines.append))
    assert {k: o.result for k, o in done.items()} == {"a": 2, "b": 8, "c": 6, "d": 8}
    assert {k: o.status for k, o in done.items()} == {
        "a": "reused", "b": "ran", "c": "ran", "d": "reused",
    }  # fmt: skip
    reused = [line.split(":")[0] for line in lines if ": reused" in line]
    assert reused == ["[jobs] a", "[jobs] d"]
    ran = [line.split(":")[0] for line in lines if line.endswith(": running")]
    assert ran == ["[jobs] b", "[jobs] c"]
    assert json.loads(record_path(records, "b").read_text())["result"] == 8


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (Linux ``/proc``)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_killed_scheduler_takes_its_workers_with_it(tmp_path):
    """SIGKILL the process running the jobs: its pool workers, busy in a long job, end within
    seconds instead of training on into the folder a rerun works in."""
    import signal
    import subprocess
    import sys
    import time

    script = (
        "import time\n"
        "from geomprompt.cluster.executors import Pool\n"
        "from geomprompt.jobs import Execution, Job, run_jobs\n"
        "jobs = [Job('a', time.sleep, (120,)), Job('b', time.sleep, (120,))]\n"
        "with Pool(2) as pool:\n"
        "    run_jobs(jobs, Execution(executor=pool))\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    workers: list[int] = []
    try:
        deadline = time.time() + 60
        while time.time() < deadline and len(workers) < 2:
            time.sleep(0.5)
            workers = [
                p
                for p in _children(proc.pid)
                if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()
                and b"resource_tracker" not in Path(f"/proc/{p}/cmdline").read_bytes()
            ]
        assert len(workers) == 2, workers
        time.sleep(2)  # the workers are inside their jobs
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 15
        while time.time() < deadline and any(_alive(p) for p in workers):
            time.sleep(0.5)
        assert not any(_alive(p) for p in workers), "workers outlived the killed scheduler"
    finally:
        proc.kill()
        for p in workers:
            if _alive(p):
                os.kill(p, 9)

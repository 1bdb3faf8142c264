"""Fake runs of a reproduce plan for job processes: module-level (submitit pickles them by
reference) in a module that imports nothing heavy (each job process imports it)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path


def fake_run(run, state) -> None:
    """A run for job processes: writes what marks it finished (or raises when its name is
    ``$GP_TEST_FAIL``), appends when it ran to ``$GP_TEST_CALLS``, and checks that every run
    it needs left its output."""
    start = time.time()
    for need in run.needs:  # what a real run would read
        path = Path(run.path).parents[2] / need
        assert path.exists(), f"{run.name} started before {need} left {path}"
    time.sleep(0.3)
    if run.name == os.environ.get("GP_TEST_FAIL"):
        raise RuntimeError(f"{run.name}: CUDA out of memory (planted)")
    write_finished(run)
    line = {"name": run.name, "state": state, "start": start, "end": time.time()}
    with open(os.environ["GP_TEST_CALLS"], "a") as f:
        f.write(json.dumps(line) + "\n")


def write_finished(run) -> None:
    """What marks ``run`` finished for the plan: a training's ``best/`` and summary, an
    evaluation's JSON, a sweep's ``sweep.json``."""
    if run.kind == "train":
        (run.path / "best").mkdir(parents=True, exist_ok=True)
        (run.path / "summary.json").write_text("{}")
    elif run.kind == "eval":
        run.path.parent.mkdir(parents=True, exist_ok=True)
        run.path.write_text("{}")
    else:
        run.path.mkdir(parents=True, exist_ok=True)
        (run.path / "sweep.json").write_text("[]")

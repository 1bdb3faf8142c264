"""A plan's runs through submitit: the graph's order, failures, preemption and requeue, SLURM's
sbatch options and environment, ``--status``, and the settings refused before anything is
submitted.

No cluster here: submitit's own ``LocalExecutor`` runs the preempted plan (real subprocesses,
real pickling, real signals), and ``tests/fake_slurm.py`` puts ``sbatch``, ``srun``, ``sacct``,
``squeue``, ``scancel`` and ``scontrol`` on ``PATH`` that run the submitted script here and
answer as SLURM does.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from fake_runs import fake_run
from geomprompt.cli import main
from geomprompt.cluster.executors import job_folder, requeues
from geomprompt.cluster.options import ClusterConfig, slurm_minutes
from geomprompt.cluster.status import format_status, plan_status
from geomprompt.reproduce import Segmenter, build_plan, paper_segmenters, run_plan
from helpers import write_tiny_dataset

pytest.importorskip("submitit")

TESTS = Path(__file__).parent


@pytest.fixture
def job_env(monkeypatch):
    """Job processes import this file's functions (submitit pickles them by reference)."""
    path = os.environ.get("PYTHONPATH", "")
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in (str(TESTS), path) if p))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


@pytest.fixture
def fake_slurm(tmp_path, monkeypatch, job_env) -> Path:
    """The fake SLURM first on ``PATH``; returns its state folder. Its job ids start at 1000
    in every test, so submitit's shared ``sacct`` cache is cleared (a cluster never reuses
    an id)."""
    import submitit

    import fake_slurm

    submitit.SlurmJob.watcher.clear()
    state = tmp_path / "slurm-state"
    fake_slurm.install(tmp_path / "bin", state)
    monkeypatch.setenv("PATH", f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}")
    return state


FAKE = {kind: fake_run for kind in ("train", "eval", "sweep")}


def _paper_plan(tmp_path: Path, out: Path, experiments: tuple[str, ...] = ("recovery",)):
    data = write_tiny_dataset(tmp_path / "SUNRGBD", n_train=4, n_test=2, size=(16, 16))
    ckpt = tmp_path / "SUNRGBD_DFormer_Base.pth"
    ckpt.write_bytes(b"not a real checkpoint")
    segs = paper_segmenters({"dformer": str(ckpt)})
    return build_plan(out, data, segs, list(experiments), report=False)


# ------------------------------------------------------------------- fake SLURM
def test_plan_on_fake_slurm(tmp_path, fake_slurm, monkeypatch) -> None:
    """The sbatch script carries what was asked for; a failed run marks its dependents skipped
    with the reason and shows in ``--status`` with its log and rerun command; the same command
    again runs only what is left, each run after the runs it needs have finished."""
    calls = tmp_path / "calls.jsonl"
    monkeypatch.setenv("GP_TEST_CALLS", str(calls))
    out = tmp_path / "out"
    plan = _paper_plan(tmp_path, out)  # Recovery on DFormer-Base, then its sweep
    recovery, sweep = "runs/dformer_base/recovery", "sweeps/dformer_base/robustness"
    monkeypatch.setenv("GP_TEST_FAIL", recovery)
    cluster = ClusterConfig(
        executor="slurm", slurm_partition="gpu", slurm_account="lab", slurm_qos="high",
        gpus_per_run=1, cpus_per_run=4, mem_per_run="32G", time_per_run="1:30:00",
        slurm_extra=["constraint=a100", "exclusive=user"],
    )  # fmt: skip
    lines: list[str] = []
    status = run_plan(plan, log=lines.append, executors=FAKE, cluster=cluster)
    assert status[recovery].startswith("failed: RuntimeError: ") and "planted" in status[recovery]
    assert status[sweep] == f"skipped: needs {recovery} (failed)"
    assert not calls.exists()  # the sweep never started

    train = job_folder(out / "jobs", recovery)
    (script,) = train.glob("*_submission.sh")
    text = script.read_text()
    for option in (
        "--partition=gpu", "--account=lab", "--qos=high", "--gpus-per-node=1",
        "--ntasks-per-node=1", "--cpus-per-task=4", "--mem=32G", "--time=90",
        "--constraint=a100", "--exclusive=user", "--signal=USR2@90", "--nodes=1",
    ):  # fmt: skip
        assert f"#SBATCH {option}\n" in text, (option, text)
    assert f"--output={train}/%j_0_log.out" in text
    print(f"\n--- {script.name}\n{text}")  # noqa: T201 (shown with -s)

    table = format_status(plan_status(out))
    print(table)  # noqa: T201
    assert f"rerun: {plan.get(recovery).command()}" in table
    assert "| RuntimeError: runs/dformer_base/recovery: CUDA out of memory (planted)" in table
    row = {r.name: r for r in plan_status(out)}
    assert (row[recovery].state, row[sweep].state) == ("failed", "skipped")

    monkeypatch.delenv("GP_TEST_FAIL")
    again = run_plan(plan, log=lines.append, executors=FAKE, cluster=cluster)
    assert set(again.values()) == {"ran"}
    ran = {c["name"]: c for c in map(json.loads, calls.read_text().splitlines())}
    assert sorted(ran) == [recovery, sweep] and ran[sweep]["start"] >= ran[recovery]["end"]
    table = format_status(plan_status(out))
    print(table)  # noqa: T201
    assert {r.state for r in plan_status(out)} == {"finished"}
    again = run_plan(plan, log=lines.append, executors=FAKE, cluster=cluster)
    assert set(again.values()) == {"done"} and len(calls.read_text().splitlines()) == 2


def test_a_rerun_waits_on_the_jobs_still_queued_instead_of_submitting_them_again(
    tmp_path, fake_slurm
) -> None:
    """The submitting process stopped while its jobs wait in the queue: the same plan again
    finds each queued job by its folder's ``submitted.json`` and waits on it; a changed call is
    submitted anew."""
    import operator

    from geomprompt.cluster.executors import plan_executor
    from geomprompt.jobs import Execution, Job, run_jobs

    (fake_slurm / "hold").write_text("")  # the cluster is full: jobs stay PENDING
    cluster = ClusterConfig(executor="slurm", gpus_per_run=0, time_per_run="5")
    job = Job("sum", operator.add, (2, 3))
    first = plan_executor(cluster, tmp_path / "jobs").submit(job, job.fn, job.args)
    assert not first.done() and len(list(fake_slurm.glob("*.json"))) == 1
    from geomprompt.cluster.executors import job_folder
    from geomprompt.cluster.status import _submitted_state

    folder = job_folder(tmp_path / "jobs", "sum")
    record = json.loads((folder / "submitted.json").read_text())
    assert _submitted_state(folder, record) == ("queued", "")  # --status of a PENDING job
    lines: list[str] = []
    rerun = Execution(
        log=lines.append,
        executor=plan_executor(cluster, tmp_path / "jobs", 1, Execution(log=lines.append).say),
    )
    (fake_slurm / "hold").unlink()
    done = run_jobs([job], rerun)
    assert (done["sum"].status, done["sum"].result) == ("ran", 5)
    assert len(list(fake_slurm.glob("*.json"))) == 1, "the queued job was submitted again"
    said = "\n".join(lines)
    assert re.search(r"its job 1000 is still (PENDING|RUNNING): waiting on it", said), said
    changed = Job("sum", operator.add, (2, 4))
    again = run_jobs([changed], Execution(log=lines.append, executor=rerun.executor))
    assert again["sum"].result == 6 and len(list(fake_slurm.glob("*.json"))) == 2


# ------------------------------------------------------ preemption (LocalExecutor)
def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            if int(stat.read_text().rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(stat.parent.name))
        except (OSError, ValueError, IndexError):
            continue
    return out


def _preempt_when_checkpointed(run_path: Path, folder: Path, done: list) -> None:
    """Send SIGUSR2 (SLURM's preemption signal for submitit) to the training's task once it
    has written its first checkpoint."""
    deadline = time.time() + 240
    while time.time() < deadline:
        record = folder / "submitted.json"
        if (run_path / "last" / "trainer_state.pt").exists() and record.exists():
            controller = int(json.loads(record.read_text())["job_id"])
            for task in _children(controller):
                os.kill(task, signal.SIGUSR2)
                done.append(task)
            return
        time.sleep(0.02)


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux /proc")
def test_tiny_plan_on_submitit_local_is_requeued_and_resumes_bit_equal(tmp_path, job_env):
    from geomprompt.models import create_model
    from geomprompt.models.io import save_pretrained

    data = write_tiny_dataset(tmp_path / "data", n_train=6, n_test=2, size=(32, 32))
    torch.manual_seed(0)
    seg = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    save_pretrained(seg, tmp_path / "seg", task="segmenter")
    overrides = {
        "train": {
            "epochs": 3, "batch_size": 2, "effective_batch": 4, "crop": "32x32", "scales": [1.0],
            "encoder": "vit_tiny_patch16_224", "image_size": 32, "warmup_epochs": 0,
            "val_fraction": 0.34, "workers": 0, "device": "cpu", "checkpoint_every": 0,
        },
    }  # fmt: skip
    segs = [Segmenter("dformer", "dformer_tiny", str(tmp_path / "seg"))]

    def plan(out: Path):  # its training alone: each job process costs seconds to start
        whole = build_plan(out, data, segs, ["main"], overrides=overrides, report=False)
        return dataclasses.replace(whole, runs=[r for r in whole.runs if r.kind == "train"])

    ref = plan(tmp_path / "ref")
    run_plan(ref, log=lambda _: None)  # uninterrupted, in this process
    out = tmp_path / "out"
    preempted = plan(out)
    train = next(r for r in preempted.runs if r.kind == "train")
    folder = job_folder(out / "jobs", train.name)
    signalled: list[int] = []
    watcher = threading.Thread(
        target=_preempt_when_checkpointed, args=(train.path, folder, signalled), daemon=True
    )
    watcher.start()
    cluster = ClusterConfig(executor="submitit-local", gpus_per_run=0)
    status = run_plan(preempted, log=lambda _: None, cluster=cluster, jobs=2)
    watcher.join(5)
    assert signalled, "the training ended before its first checkpoint was seen"
    assert {v for v in status.values() if not v.startswith("skipped")} == {"ran"}, status
    (job_id,) = set((folder / "starts").read_text().split())
    assert requeues(folder, job_id) == 1
    said = "".join(p.read_text() for p in folder.glob("*_0_log.*"))
    assert "this job is preempted" in said and "Requeued job" in said, said
    assert f"resuming {train.path} at optimizer step 1" in said, said
    worst = 0.0
    for name in ("model.safetensors", "ema.safetensors"):
        a = load_file(str(ref.get(train.name).path / "last" / name))
        b = load_file(str(train.path / "last" / name))
        assert a.keys() == b.keys()
        worst = max([worst, *((a[k].double() - b[k].double()).abs().max().item() for k in a)])
    print(f"\nmax |weight difference| to the uninterrupted run: {worst}")  # noqa: T201
    assert worst == 0.0
    table = format_status(plan_status(out))
    print(table)  # noqa: T201
    assert f"{train.name}  finished" in table and "1 time" in table


# ------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("flags", "said"),
    [
        (["--executor", "pbs"], "invalid choice: 'pbs'"),
        (["--slurm-partition", ""], "--slurm-partition '': expected a SLURM name"),
        (["--slurm-account", "my lab"], "--slurm-account 'my lab': expected a SLURM name"),
        (["--gpus-per-run", "-1"], "--gpus-per-run -1: expected a whole number >= 0"),
        (["--nodes-per-run", "0"], "--nodes-per-run 0: expected a whole number >= 1"),
        (["--mem-per-run=-4G"], "--mem-per-run '-4G': expected a size in SLURM's format"),
        (["--time-per-run=-10"], "--time-per-run '-10': expected one of SLURM's time"),
        (["--time-per-run", "1:2:3:4"], "--time-per-run '1:2:3:4': expected one of SLURM's"),
        (["--time-per-run", "0"], "--time-per-run '0': expected a time above zero"),
        (["--slurm-extra", "constraint"], "--slurm-extra 'constraint': expected KEY=VALUE"),
        (["--slurm-extra", "time=5"], "--slurm-extra 'time=5': time is set by --time-per-run"),
    ],
)
def test_settings_slurm_would_refuse_are_errors(flags, said, capsys) -> None:
    try:
        code = main(["reproduce", "--print", *flags])
    except SystemExit as stop:  # argparse's own refusal of a choice
        code = stop.code
    assert code == 2
    assert said in capsys.readouterr().err


def test_status_of_a_folder_without_a_plan_says_so(tmp_path, capsys) -> None:
    assert main(["reproduce", "--status", str(tmp_path)]) == 2
    assert f"--status {tmp_path}: no plan there" in capsys.readouterr().err


def test_slurm_time_formats() -> None:
    assert [slurm_minutes(t) for t in ("90", "90:30", "1:30:00", "2-0", "1-2:30", "1-0:0:1")] == [
        90, 91, 90, 2880, 1590, 1441,
    ]  # fmt: skip


def test_executor_needs_are_checked_before_anything_is_submitted(tmp_path, monkeypatch) -> None:
    plan = _paper_plan(tmp_path, tmp_path / "out")
    monkeypatch.setitem(sys.modules, "submitit", None)  # as if never installed
    with pytest.raises(ModuleNotFoundError, match=r"submitit is not installed.*\[cluster\]"):
        run_plan(plan, executors=FAKE, cluster=ClusterConfig(executor="slurm"))
    monkeypatch.delitem(sys.modules, "submitit")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(ValueError, match="sbatch, srun, sacct not found on PATH"):
        run_plan(plan, executors=FAKE, cluster=ClusterConfig(executor="slurm"))
    with pytest.raises(ValueError, match="--nproc-per-node 2 runs torchrun"):
        plan.nproc_per_node = 2
        run_plan(plan, executors=FAKE, cluster=ClusterConfig(executor="submitit-local"))
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------- two ranks from SLURM
@pytest.mark.slow
@pytest.mark.skipif(not torch.distributed.is_available(), reason="no torch.distributed")
def test_two_ranks_on_slurm_variables_match_one_process(tmp_path, fake_slurm, monkeypatch):
    """``--gpus-per-run 2``: one sbatch job of two tasks whose ranks come from SLURM's
    variables (submitit's ``TorchDistributedEnvironment``), DDP on gloo, gives the weights of
    one process with the same effective batch (as under ``torchrun``,
    ``tests/test_distributed.py``)."""
    from geomprompt.cluster.executors import plan_executor
    from geomprompt.config import config_from_mapping
    from geomprompt.jobs import Execution, Job, run_jobs
    from geomprompt.reproduce.runner import run_command
    from geomprompt.training.config import SegmenterTrainConfig

    data = write_tiny_dataset(tmp_path / "data", n_train=10, n_test=2, size=(32, 32))
    values = {
        "data": str(data), "segmenter": "dformer_tiny", "decoder_channels": 32, "epochs": 1,
        "batch_size": 2, "effective_batch": 4, "crop": "32x32", "scales": [1.0], "workers": 0,
        "warmup_epochs": 0, "val_fraction": 0.2, "lr": 1e-3, "device": "cpu",
        "grad_clip": 1000.0,
    }  # fmt: skip
    one = config_from_mapping({**values, "out": str(tmp_path / "one")}, SegmenterTrainConfig)
    two = config_from_mapping({**values, "out": str(tmp_path / "two")}, SegmenterTrainConfig)
    monkeypatch.setenv("MASTER_PORT", "29547")  # the other distributed tests use 29517-29531
    cluster = ClusterConfig(executor="slurm", gpus_per_run=2, time_per_run="10")
    job = Job("two", run_command, ("train-segmenter", two), distributed=True)
    executor = plan_executor(cluster, tmp_path / "jobs")
    done = run_jobs([job], Execution(log=lambda _: None, executor=executor))
    assert done["two"].status == "ran", done["two"].why
    script = next((tmp_path / "jobs" / "two").glob("*_submission.sh")).read_text()
    assert "#SBATCH --ntasks-per-node=2\n" in script and "#SBATCH --gpus-per-node=2\n" in script
    run_command("train-segmenter", one)  # one process here, accumulating two micro-batches
    s1 = json.loads((tmp_path / "one" / "summary.json").read_text())
    s2 = json.loads((tmp_path / "two" / "summary.json").read_text())
    assert (s1["world_size"], s2["world_size"]) == (1, 2)  # the ranks came from SLURM's variables
    h1, h2 = s1["history"], s2["history"]
    assert [h["loss"] for h in h2 if "loss" in h] == pytest.approx(
        [h["loss"] for h in h1 if "loss" in h], rel=1e-4, abs=1e-5
    )
    a = load_file(str(tmp_path / "one" / "last" / "model.safetensors"))
    b = load_file(str(tmp_path / "two" / "last" / "model.safetensors"))
    stats = ("running_mean", "running_var", "num_batches_tracked")  # rank 0's under DDP
    assert a.keys() == b.keys()
    for key in (k for k in a if not k.endswith(stats)):
        torch.testing.assert_close(b[key], a[key], rtol=1e-6, atol=1e-12, msg=key)
    state = torch.load(tmp_path / "two" / "last" / "trainer_state.pt", weights_only=True)
    assert state["step"] == 2  # 8 training images, 4 per step: two ranks of 2

"""Killed for real and resumed: ``geomprompt train`` / ``train-segmenter`` under SIGKILL.

Each test starts the CLI in a subprocess on a tiny dataset, kills it (``SIGKILL``) once after an
optimizer step drawn by the test and once in the middle of writing ``last/``, resumes it with
``--resume`` and checks that the resumed process starts at the step ``last/`` records, runs only
the remaining steps, and ends with the weights, EMA, optimizer state and history of a run that
was never interrupted; and that ``last/`` can be loaded after every kill (the previous
checkpoint, never half of one).

The processes are stopped at those points by a ``sitecustomize`` module that the test writes and
puts on ``PYTHONPATH`` (:data:`HOOKS`): the library has no test hook.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from geomprompt.cli import main
from geomprompt.models import create_model
from geomprompt.models.io import from_pretrained, save_pretrained
from geomprompt.training.checkpoint import load_last, save_checkpoint
from helpers import write_tiny_dataset

#: Imported by every Python process started with this folder on ``PYTHONPATH``; does nothing
#: unless ``GP_TEST_MARK`` is set. Then it appends the number of optimizer steps this process
#: has taken to ``GP_TEST_STEP_LOG`` after each one, and holds the process (writes
#: ``GP_TEST_MARK`` and sleeps, for the test to kill it) after its ``GP_TEST_PAUSE_AT``-th
#: optimizer step, or when ``last/`` of step ``N`` is being swapped in with
#: ``GP_TEST_STALL=before:N`` (the temporary folder is complete, nothing renamed yet) or
#: ``GP_TEST_STALL=between:N`` (``last/`` already renamed to ``.last.old``, the new one not yet
#: in place).
HOOKS = """
import os

if os.environ.get("GP_TEST_MARK"):
    import time

    import torch
    from torch.optim.optimizer import register_optimizer_step_post_hook

    _mark = os.environ["GP_TEST_MARK"]
    _log = os.environ.get("GP_TEST_STEP_LOG")
    _pause = int(os.environ.get("GP_TEST_PAUSE_AT", "0"))
    _phase, _, _stall = os.environ.get("GP_TEST_STALL", "").partition(":")
    _steps = 0

    def _hold(text):
        with open(_mark + ".part", "w") as f:
            f.write(text)
        os.replace(_mark + ".part", _mark)
        time.sleep(300)

    def _after_step(optimizer, args, kwargs):
        global _steps
        _steps += 1
        if _log:
            with open(_log, "a") as f:
                f.write(f"{_steps}\\n")
        if _steps == _pause:
            _hold(f"after optimizer step {_steps}")

    register_optimizer_step_post_hook(_after_step)
    _rename = os.rename

    def _rename_or_hold(src, dst, *args, **kwargs):
        s, d = os.path.basename(os.fspath(src)), os.path.basename(os.fspath(dst))
        first = (s, d) == ("last", ".last.old")
        second = (s, d) == (".last.tmp", "last")
        if (_phase == "before" and first) or (_phase == "between" and second):
            tmp = os.path.join(os.path.dirname(os.fspath(src)), ".last.tmp", "trainer_state.pt")
            if torch.load(tmp, weights_only=True)["step"] == int(_stall):
                _hold(f"{_phase} the renames of last/ for step {_stall}")
        return _rename(src, dst, *args, **kwargs)

    os.rename = _rename_or_hold
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data"), n_train=10, n_test=2)


@pytest.fixture(scope="module")
def seg_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    return save_pretrained(model, tmp_path_factory.mktemp("seg") / "ckpt")


@pytest.fixture(scope="module")
def hooks(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("hooks")
    (folder / "sitecustomize.py").write_text(HOOKS)
    return folder


@pytest.fixture
def draw():
    """A random generator whose seed is in every failure message (``GP_TEST_SEED`` replays)."""
    seed = int(os.environ.get("GP_TEST_SEED", random.randrange(1_000_000)))
    return random.Random(seed), f"GP_TEST_SEED={seed}"


# 8 train images (2 of 10 carved out for validation), batch 2, effective batch 4:
# accumulation 2, two optimizer steps per epoch.
COMMON = [
    "--batch-size", "2", "--effective-batch", "4", "--crop", "64x64", "--scales", "0.75,1.0",
    "--workers", "0", "--val-fraction", "0.2", "--checkpoint-every", "1", "--device", "cpu",
]  # fmt: skip


def _prompt_args(data: Path, seg_ckpt: Path) -> list[str]:
    return [
        "train", "--data", str(data), "--segmenter", "dformer_tiny",
        "--segmenter-checkpoint", str(seg_ckpt), "--encoder", "vit_tiny_patch16_224",
        "--image-size", "64", "--epochs", "3", "--warmup-epochs", "1", "--method", "recovery",
        "--lr-encoder", "3e-4", "--lr-decoder", "1e-3", "--ema-rate", "0.1", *COMMON,
    ]  # fmt: skip


def _segmenter_args(data: Path) -> list[str]:
    return [
        "train-segmenter", "--data", str(data), "--segmenter", "dformer_tiny",
        "--decoder-channels", "32", "--epochs", "2", "--warmup-epochs", "1", "--lr", "1e-3",
        "--ema", "--ema-rate", "0.1", *COMMON,
    ]  # fmt: skip


class Run:
    """One ``python -m geomprompt`` process writing to ``out``; its logs live in ``logs``."""

    def __init__(self, args, out: Path, hooks: Path, name: str, resume=False, **hold) -> None:
        self.logs = out.parent / f"{out.name}.{name}"
        self.logs.mkdir(parents=True)
        self.mark, self.step_log = self.logs / "held", self.logs / "steps"
        env = {
            **os.environ,
            "OMP_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([str(hooks), os.environ.get("PYTHONPATH", "")]),
            "GP_TEST_MARK": str(self.mark),
            "GP_TEST_STEP_LOG": str(self.step_log),
        }
        if "pause_at" in hold:
            env["GP_TEST_PAUSE_AT"] = str(hold["pause_at"])
        if "stall" in hold:
            env["GP_TEST_STALL"] = hold["stall"]
        command = [sys.executable, "-m", "geomprompt", *args, "--out", str(out)]
        command += ["--resume"] if resume else []
        self.stdout = open(self.logs / "stdout", "w")  # noqa: SIM115
        self.stderr = open(self.logs / "stderr", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(command, env=env, stdout=self.stdout, stderr=self.stderr)

    def output(self) -> str:
        self.stdout.flush()
        self.stderr.flush()
        return (self.logs / "stdout").read_text() + (self.logs / "stderr").read_text()[-3000:]

    def kill_when_held(self, timeout: float = 240) -> str:
        """Wait until the hook holds the process, then SIGKILL it; returns where it was held."""
        end = time.monotonic() + timeout
        while not self.mark.exists():
            if self.proc.poll() is not None:
                pytest.fail(
                    f"ended (rc {self.proc.returncode}) before it was held:\n{self.output()}"
                )
            if time.monotonic() > end:
                self.close()
                pytest.fail(f"not held within {timeout} s:\n{self.output()}")
            time.sleep(0.05)
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        assert self.proc.returncode == -signal.SIGKILL
        return self.mark.read_text()

    def finish(self, timeout: float = 240) -> None:
        try:
            rc = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.close()
            raise
        assert rc == 0, self.output()

    def steps_taken(self) -> int:
        """Optimizer steps this process took (counted by the hook, not by the loop)."""
        return len(self.step_log.read_text().split()) if self.step_log.exists() else 0

    def close(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        self.stdout.close()
        self.stderr.close()


def _last_step(run: Path) -> int:
    """The step of the checkpoint ``load_last`` reads, after checking that it loads whole."""
    folder, model_state, ema_state, state = load_last(run)
    model = from_pretrained(folder)  # config.json + model.safetensors agree
    assert set(model_state) == set(model.state_dict())
    assert ema_state is None or set(ema_state) == set(model_state)
    return int(state["step"])


def _gap(a: torch.Tensor, b: torch.Tensor) -> str:
    return f"{(a.double() - b.double()).abs().max().item():.3g}" if a.shape == b.shape else "shape"


def _assert_same_run(run: Path, ref: Path, why: str) -> None:
    """Final weights, EMA, optimizer state, history and best/ of ``run`` equal ``ref``'s."""
    for name in ("last/model.safetensors", "last/ema.safetensors", "best/model.safetensors"):
        got, want = load_file(str(run / name)), load_file(str(ref / name))
        assert got.keys() == want.keys(), name
        for key in want:
            same = torch.equal(got[key], want[key])
            assert same, f"{name}: {key} differs by {_gap(got[key], want[key])} {why}"
    got = torch.load(run / "last" / "trainer_state.pt", weights_only=True)
    want = torch.load(ref / "last" / "trainer_state.pt", weights_only=True)
    assert (got["step"], got["best"], got["best_epoch"]) == (
        want["step"],
        want["best"],
        want["best_epoch"],
    ), why
    assert got["history"] == want["history"], why
    go, wo = got["optimizer"], want["optimizer"]
    assert go["param_groups"] == wo["param_groups"], why
    assert go["state"].keys() == wo["state"].keys(), why
    for i, entry in wo["state"].items():
        for key, value in entry.items():
            same = torch.equal(go["state"][i][key], value)
            assert same, (
                f"optimizer state {i}.{key} differs by {_gap(go['state'][i][key], value)} {why}"
            )
    summary = json.loads((run / "summary.json").read_text())
    assert summary["history"] == json.loads((ref / "summary.json").read_text())["history"]


def _assert_started_at(process: Run, run: Path, step: int, why: str) -> None:
    said = process.output()
    first = said.splitlines()[0] if said else "nothing"
    expected = f"resuming {run} at optimizer step {step} "
    assert expected in said, f"the resumed process did not start at step {step} ({first}) {why}"


def _kill_twice_and_finish(args, tmp_path, hooks, draw, total, stall_phase) -> None:
    """Kill after a drawn optimizer step, kill in a drawn write of last/, resume, compare."""
    rng, seed = draw
    k = rng.randint(2, total - 1)  # last/ of step k - 1 >= 1 exists when it is killed
    j = rng.randint(k, total)  # the resumed process starts at k - 1; j is its first step or later
    why = f"(killed after step {k}, then {stall_phase} the write of step {j}; {seed})"
    run = tmp_path / "run"
    ref = Run(args, tmp_path / "ref", hooks, "ref")  # uninterrupted, on the other core
    runs = [ref]
    try:
        first = Run(args, run, hooks, "first", pause_at=k)
        runs.append(first)
        first.kill_when_held()
        assert _last_step(run) == k - 1, why

        second = Run(args, run, hooks, "second", resume=True, stall=f"{stall_phase}:{j}")
        runs.append(second)
        second.kill_when_held()
        _assert_started_at(second, run, k - 1, why)
        assert second.steps_taken() == j - (k - 1), why
        held = sorted(p.name for p in run.iterdir())
        if stall_phase == "between":  # last/ renamed away: only .last.old holds a checkpoint
            state = not (run / "last").exists() and (run / ".last.old").is_dir()
        else:  # the new checkpoint is complete in .last.tmp, last/ untouched
            state = (run / "last").is_dir() and (run / ".last.tmp" / "trainer_state.pt").is_file()
        assert state, f"not held {stall_phase} the renames: the run folder holds {held} {why}"
        assert _last_step(run) == j - 1, why  # the previous step's, loadable

        third = Run(args, run, hooks, "third", resume=True)
        runs.append(third)
        third.finish()
        _assert_started_at(third, run, j - 1, why)
        assert third.steps_taken() == total - (j - 1), why
        summary = json.loads((run / "summary.json").read_text())
        assert (summary["start_step"], summary["steps"]) == (j - 1, total), why
        assert not (run / ".last.old").exists() and not (run / ".last.tmp").exists()

        ref.finish()
        assert ref.steps_taken() == total
        _assert_same_run(run, tmp_path / "ref", why)
    finally:
        for r in runs:
            r.close()


@pytest.mark.slow
def test_train_killed_after_a_step_and_inside_a_checkpoint_write_resumes_exactly(
    data, seg_ckpt, hooks, draw, tmp_path
):
    # Recovery: its corruptions add per-sample randomness that resuming must replay too.
    args = _prompt_args(data, seg_ckpt)
    _kill_twice_and_finish(args, tmp_path, hooks, draw, total=6, stall_phase="between")


@pytest.mark.slow
def test_train_segmenter_killed_after_a_step_and_inside_a_checkpoint_write_resumes_exactly(
    data, hooks, draw, tmp_path
):
    args = _segmenter_args(data)
    _kill_twice_and_finish(args, tmp_path, hooks, draw, total=4, stall_phase="before")


def test_train_segmenter_resume_through_the_cli(data, tmp_path, capsys):
    # The bug: last/ holds the segmenter's own keys, resume loaded them into FrozenSegmenter.
    args = [*_segmenter_args(data), "--out", str(tmp_path / "run")]
    assert main([*args, "--epochs", "1"]) == 0
    before = load_file(str(tmp_path / "run" / "last" / "model.safetensors"))
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0
    assert f"resuming {tmp_path / 'run'} at optimizer step 2 " in capsys.readouterr().out
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert (summary["start_step"], summary["steps"]) == (2, 4)
    after = load_file(str(tmp_path / "run" / "last" / "model.safetensors"))
    assert after.keys() == before.keys()
    assert any(not torch.equal(after[k], before[k]) for k in before)


def test_a_swap_interrupted_twice_keeps_a_checkpoint(tmp_path, monkeypatch):
    """A crash between the renames leaves only ``.last.old``; the next write must keep it until
    its own folder is in place (a second crash there still finds a checkpoint)."""
    model = create_model("dformer_tiny", num_classes=4, decoder_channels=8)

    def save(step: int) -> None:
        save_checkpoint(tmp_path, "last", model, trainer_state={"step": step})

    save(1)
    (tmp_path / "last").rename(tmp_path / ".last.old")  # as a kill between the renames leaves it
    assert _last_step(tmp_path) == 1

    class Killed(Exception):
        pass

    real = Path.rename

    def rename(self, target):
        if self.name == ".last.tmp":
            raise Killed  # the process dies just before its new folder takes the place of last/
        return real(self, target)

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(Killed):
        save(2)
    assert _last_step(tmp_path) == 1
    monkeypatch.undo()
    save(3)
    assert _last_step(tmp_path) == 3 and not (tmp_path / ".last.old").exists()


def test_a_run_killed_mid_swap_still_resolves_its_checkpoint(data, seg_ckpt, tmp_path, capsys):
    """Wherever a run folder is taken as a checkpoint (``resolve_checkpoint_dir``, and so every
    command), a kill between the two renames of a swap leaves ``.best.old`` / ``.last.old``
    holding the checkpoint: it is used, and the command says which."""
    from geomprompt.models.io import resolve_checkpoint_dir

    model = from_pretrained(seg_ckpt)
    run = tmp_path / "run"
    save_checkpoint(run, "last", model, trainer_state={"step": 2})
    save_checkpoint(run, "best", model)
    (run / "best").rename(run / ".best.old")  # killed while best/ was being replaced
    assert resolve_checkpoint_dir(run) == run / ".best.old"
    (run / "last").rename(run / ".last.old")
    assert resolve_checkpoint_dir(run) == run / ".best.old"
    (run / ".best.old").rename(tmp_path / "elsewhere")  # no best at all, last/ mid-swap
    assert resolve_checkpoint_dir(run) == run / ".last.old"
    assert set(from_pretrained(run).state_dict()) == set(model.state_dict())
    argv = ["eval", "--data", str(data), "--segmenter", "dformer_tiny", "--segmenter-checkpoint",
            str(run), "--depth-source", "gt", "--protocol", "single", "--no-progress",
            "--workers", "0", "--out", str(tmp_path / "r.json")]  # fmt: skip
    assert main(argv) == 0
    err = capsys.readouterr().err
    assert (f"--segmenter-checkpoint {run}: the run has no best/ and was stopped while replacing "
            f"last/, so its previous last checkpoint {run / '.last.old'} is used") in err  # fmt: skip
    assert json.loads((tmp_path / "r.json").read_text())["num_images"] == 2

"""``geomprompt reproduce``: the paper's plan covers its tables, the printed commands parse back
into the planned configs, the counts add up, and a tiny plan runs end to end, resumably."""

from __future__ import annotations

import json
import operator
import os
import re
import shlex
import time
from pathlib import Path

import pytest
import torch

from fake_runs import write_finished
from geomprompt.cli import build_parser, main
from geomprompt.config import config_from_args
from geomprompt.evaluation.config import EvalConfig, SweepConfig
from geomprompt.jobs import Execution, Job, run_jobs
from geomprompt.reports.cli import ReportConfig
from geomprompt.reproduce import Segmenter, build_plan, paper_segmenters, run_plan
from geomprompt.reproduce.plan import commands_of
from geomprompt.reproduce.runner import config_path, run_state
from geomprompt.training.config import ABLATIONS, PromptTrainConfig
from helpers import write_tiny_dataset

DFORMER, GEMINI = "dformer_base", "geminifusion_mit_b3"
SEVEN = ("quantize", "hole", "dropout", "noise", "blur", "banding", "scale_shift")
SEVERITIES = [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9]

#: Every row of the paper's tables, as (segmenter, what), written from the paper.
PAPER_ROWS = {
    # Table "Evaluation on DFormer and GeminiFusion": GT depth, RGB-only, DA2, DA2 [Hypersim],
    # Metric3Dv2, GeomPrompt, for both segmenters.
    *((s, src) for s in (DFORMER, GEMINI)
      for src in ("gt", "zeros", "da2", "da2-metric-indoor", "metric3d", "geomprompt")),
    # Table "Naive baselines and references": RGB-only, Luminance Gray, Laplacian Edges, Scharr,
    # Canny, GeomPrompt, for both segmenters.
    *((s, src) for s in (DFORMER, GEMINI)
      for src in ("zeros", "luminance", "laplacian", "scharr", "canny", "geomprompt")),
    # Figure / table of GeomPrompt-Recovery on DFormer: degraded depth vs recovered prompt for
    # every corruption of the family, severities 0.1..0.9.
    *((DFORMER, f"{src}:{c}") for src in ("broken", "recovery") for c in SEVEN),
    # Figure "Training ablations" (against the full model).
    *((DFORMER, a) for a in ABLATIONS),
}  # fmt: skip


@pytest.fixture(scope="module")
def sun(tmp_path_factory) -> dict[str, Path]:
    """A fake SUN RGB-D folder (40 train / 4 test images) and fake official files."""
    root = tmp_path_factory.mktemp("sun")
    data = write_tiny_dataset(root / "SUNRGBD", n_train=40, n_test=4, size=(16, 16))
    files = {"data": data}
    for key, name in (("dformer", "SUNRGBD_DFormer_Base.pth"), ("gf", "mit-b3.pth.tar")):
        files[key] = root / name
        files[key].write_bytes(b"not a real checkpoint")
    for key in ("da2", "da2m"):
        files[key] = root / key
        files[key].mkdir()
    files["m3d"] = root / "metric3d.onnx"
    files["m3d"].write_bytes(b"")
    return files


def _argv(sun, out, *extra: str) -> list[str]:
    return [
        "reproduce", "--data", str(sun["data"]), "--out", str(out),
        "--dformer-checkpoint", str(sun["dformer"]), "--geminifusion-checkpoint", str(sun["gf"]),
        *extra,
    ]  # fmt: skip


def _script(capsys, argv: list[str]) -> str:
    assert main(argv) == 0
    return capsys.readouterr().out


def _parse(command: str):
    """The command's namespace and config, parsed by the real ``geomprompt`` parser."""
    words = shlex.split(command)
    if words[0] == "torchrun":
        words = words[words.index("-m") + 1 :]
    assert words[0] == "geomprompt"
    args = build_parser().parse_args(words[1:])
    classes = {"train": PromptTrainConfig, "eval": EvalConfig, "sweep": SweepConfig}
    return args, config_from_args(args, classes.get(args.command, ReportConfig))


def _rows(commands: list[str]) -> set[tuple[str, str]]:
    """(segmenter, what) of every eval and sweep cell the commands run."""
    configs = [_parse(c) for c in commands]
    trainings = {cfg.out: cfg for args, cfg in configs if args.command == "train"}
    rows = set()
    for args, cfg in configs:
        if args.command == "eval":
            what = cfg.depth_source
            if what == "geomprompt":
                what = trainings[cfg.prompt_checkpoint].ablation or what
            rows.add((cfg.segmenter, what))
        elif args.command == "sweep":
            assert cfg.recovery_checkpoint in trainings
            assert trainings[cfg.recovery_checkpoint].method == "recovery"
            assert cfg.severities == SEVERITIES
            for corruption in cfg.corruptions or SEVEN:
                rows.update((cfg.segmenter, f"{s}:{corruption}") for s in cfg.sources)
    return rows


def _steps(n_split: int, epochs: int = 300, batch: int = 32) -> int:
    """The paper's recipe: 10% of train carved out for validation, whole steps of 32 images."""
    return epochs * ((n_split - round(0.1 * n_split)) // batch)


def _header(script: str) -> tuple[tuple[int, int], dict[str, tuple[int, int]]]:
    total = re.search(r"^# Plan: (\d+) runs? \(.*?\), (\d+) optimizer steps?", script, re.M)
    groups = re.findall(r"^#   ([\w-]+): (\d+) runs? \(.*?\), (\d+) optimizer steps?", script, re.M)
    return (int(total[1]), int(total[2])), {g: (int(n), int(s)) for g, n, s in groups}


def test_paper_plan_covers_every_table_row_and_its_commands_parse(sun, tmp_path, capsys) -> None:
    out = tmp_path / "paper"
    script = _script(capsys, _argv(sun, out, "--print"))
    commands = commands_of(script)
    assert _rows(commands) == PAPER_ROWS
    # The commands rebuild exactly the planned configs.
    plan = build_plan(
        out,
        sun["data"],
        [Segmenter("dformer", DFORMER, str(sun["dformer"])),
         Segmenter("geminifusion", GEMINI, str(sun["gf"]))],
    )  # fmt: skip
    assert len(commands) == len(plan)
    for run, command in zip(plan, commands):
        args, cfg = _parse(command)
        assert args.command == run.kind
        assert cfg == run.config, run.name
    assert cfg.results == [str(out / "results"), str(out / "sweeps")]
    assert Path(cfg.out) == out / "report"
    # Baselines without weights are kept, commented out with what they need.
    assert "# skipped when run: needs --metric3d-onnx" in script
    assert "--depth-model PATH/TO/metric3d-vit-small.onnx" in script
    for source in ("gt", "luminance", "geomprompt"):
        assert any(
            f"--depth-source {source} " in c and not c.startswith("#") for c in script.splitlines()
        )


def test_header_counts_runs_and_optimizer_steps(sun, tmp_path, capsys) -> None:
    script = _script(capsys, _argv(sun, tmp_path / "p", "--print"))
    (runs, steps), groups = _header(script)
    commands = commands_of(script)
    assert runs == len(commands) == sum(n for n, _ in groups.values())
    per_run = [int(s) for s in re.findall(r"^# runs/\S+, (\d+) optimizer steps?$", script, re.M)]
    trainings = [c for c in commands if " train " in c]
    assert len(per_run) == len(trainings) == 8  # 2 GeomPrompt, 1 Recovery, 5 ablations
    assert steps == sum(per_run) == sum(s for _, s in groups.values())
    assert set(per_run) == {_steps(40)} and _steps(40) == 300  # 36 images: 1 step per epoch
    assert set(groups) == {"main", "controls", "recovery", "ablations", "report"}
    assert groups["main"] == (14, 2 * _steps(40)) and groups["ablations"][1] == 5 * _steps(40)
    # Without the dataset at hand: SUN RGB-D's 5285 train images, 148 steps per epoch.
    plan = build_plan(tmp_path / "q", None)
    assert [r.steps for r in plan if r.kind == "train"] == [_steps(5285)] * 8
    assert plan.steps == 8 * 44400 and len(plan) == runs
    # Several processes per training: torchrun lines, the same optimizer steps.
    script8 = _script(capsys, _argv(sun, tmp_path / "p", "--print", "--nproc-per-node", "8"))
    trainings8 = [c for c in commands_of(script8) if " train " in c]
    assert all(c.startswith("torchrun --nproc_per_node=8 -m geomprompt train ") for c in trainings8)
    assert _header(script8)[0] == (runs, steps)


def test_given_weights_and_experiment_selection(sun, tmp_path, capsys) -> None:
    extra = ["--depth-anything-model", str(sun["da2"]), "--metric3d-onnx", str(sun["m3d"])]
    extra += ["--depth-anything-metric-model", str(sun["da2m"])]
    script = _script(capsys, _argv(sun, tmp_path, "--print", "--experiments", "main", *extra))
    assert "skipped when run" not in script and f"--depth-model {sun['m3d']}" in script
    (runs, _), groups = _header(script)
    assert set(groups) == {"main", "report"} and runs == 15
    # Shared runs (RGB only, GeomPrompt) are planned once, under the first experiment.
    both = build_plan(tmp_path, sun["data"], experiments=["main", "controls"])
    alone = build_plan(tmp_path, sun["data"], experiments=["controls"], report=False)
    assert len(both.of("controls")) == len(alone) - 6  # zeros, train, geomprompt x 2 segmenters
    # Without a segmenter's file its runs stay in the plan, commented out.
    argv = ["reproduce", "--print", "--out", str(tmp_path), "--experiments", "recovery"]
    script = _script(capsys, argv + ["--dformer-checkpoint", str(sun["dformer"])])
    assert "needs --geminifusion-checkpoint" not in script  # Recovery: DFormer only
    script = _script(capsys, argv + ["--every-segmenter"])
    assert script.count("# skipped when run: needs --geminifusion-checkpoint") == 2
    assert "PATH/TO/mit-b3.pth.tar" in script and "PATH/TO/SUNRGBD" in script


def test_list_names_every_experiment(capsys) -> None:
    assert main(["reproduce", "--list"]) == 0
    text = capsys.readouterr().out
    for name, runs in (("main", 14), ("controls", 14), ("recovery", 2), ("ablations", 12)):
        assert re.search(rf"^{name}\s+{runs} runs", text, re.M), text


def test_experiment_files_are_checked(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("runs:\n  - train: geomprompt\n    settings: {epochz: 3}\n")
    with pytest.raises(ValueError, match=r"bad.yaml.*epochz"):
        build_plan(tmp_path, None, experiments=[str(bad)])
    clash = tmp_path / "clash.yaml"
    clash.write_text("runs:\n  - train: geomprompt\n    settings: {epochs: 3}\n")
    with pytest.raises(ValueError, match="different settings"):
        build_plan(tmp_path, None, experiments=["main", str(clash)])
    with pytest.raises(ValueError, match="unknown experiment"):
        build_plan(tmp_path, None, experiments=["tables"])


def _fake_executors(calls: list) -> dict:
    def train(run, state):
        calls.append((run.name, state))
        (run.path / "best").mkdir(parents=True, exist_ok=True)
        (run.path / "summary.json").write_text("{}")

    def evaluate(run, state):
        calls.append((run.name, state))
        run.path.parent.mkdir(parents=True, exist_ok=True)
        run.path.write_text("{}")

    def sweep(run, state):
        calls.append((run.name, state))
        run.path.mkdir(parents=True, exist_ok=True)
        (run.path / "sweep.json").write_text("[]")

    def report(run, state):
        calls.append((run.name, state))
        return {}

    return {"train": train, "eval": evaluate, "sweep": sweep, "report": report}


def test_runner_skips_what_is_missing_and_resumes_training(sun, tmp_path) -> None:
    segs = paper_segmenters({"dformer": str(sun["dformer"])})  # no GeminiFusion file
    plan = build_plan(tmp_path, sun["data"], segs, ["main", "recovery"], report=False)
    interrupted = plan.get(f"runs/{DFORMER}/recovery").path
    (interrupted / "last").mkdir(parents=True)
    (interrupted / "last" / "trainer_state.pt").write_bytes(b"")
    calls: list = []
    status = run_plan(plan, log=lambda _: None, executors=_fake_executors(calls))
    assert (f"runs/{DFORMER}/recovery", "resume") in calls
    assert (f"runs/{DFORMER}/geomprompt", "new") in calls
    assert status[f"results/{GEMINI}/gt.json"] == "skipped: needs --geminifusion-checkpoint"
    assert status[f"results/{DFORMER}/da2.json"] == "skipped: needs --depth-anything-model"
    assert status[f"results/{DFORMER}/gt.json"] == "ran"
    assert len(calls) == 4 + 2  # DFormer: train, gt, zeros, geomprompt; Recovery, its sweep
    assert (tmp_path / "plan.sh").read_text() == plan.script()
    calls.clear()
    again = run_plan(plan, log=lambda _: None, executors=_fake_executors(calls))
    assert calls == [] and {v for v in again.values() if not v.startswith("skipped")} == {"done"}
    stopped = plan.get(f"runs/{GEMINI}/geomprompt").path
    stopped.mkdir(parents=True)
    (stopped / "config.yaml").write_text("")
    assert run_state(plan.get(f"runs/{GEMINI}/geomprompt")) == "restart"


def test_tiny_plan_runs_end_to_end_and_resumes(tmp_path) -> None:
    from geomprompt.models import create_model
    from geomprompt.models.io import save_pretrained

    data = write_tiny_dataset(tmp_path / "data", n_train=6, n_test=2, size=(32, 32))
    torch.manual_seed(0)
    seg = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    save_pretrained(seg, tmp_path / "seg", task="segmenter")
    fast = {"workers": 0, "device": "cpu", "progress": False, "protocol": "single"}
    overrides = {
        "train": {
            "epochs": 1, "batch_size": 2, "effective_batch": 4, "crop": "32x32", "scales": [1.0],
            "encoder": "vit_tiny_patch16_224", "image_size": 32, "warmup_epochs": 0,
            "val_fraction": 0.34, "workers": 0, "device": "cpu", "checkpoint_every": 0,
        },
        "eval": {**fast, "examples": 1},
        "sweep": {**fast, "corruptions": ["dropout"], "severities": [0.5], "figure": False},
    }  # fmt: skip
    segs = [Segmenter("dformer", "dformer_tiny", str(tmp_path / "seg"))]
    out = tmp_path / "out"
    plan = build_plan(out, data, segs, ["controls", "recovery"], overrides=overrides)
    assert [r.steps for r in plan if r.kind == "train"] == [1, 1]  # 4 images, batch 4, 1 epoch
    start = time.time()
    status = run_plan(plan, log=lambda _: None)
    assert set(status.values()) == {"ran"}, status
    assert time.time() - start < 120
    gt = json.loads((out / "results/dformer_tiny/luminance.json").read_text())
    assert gt["depth_source"] == "luminance" and gt["num_images"] == 2
    assert (out / "results/dformer_tiny/luminance.config.yaml").is_file()
    assert (out / "sweeps/dformer_tiny/robustness/sweep.json").is_file()
    tables = (out / "report" / "tables.md").read_text()
    assert "Luminance Gray" in tables and "Dropout" in tables
    # A second run does nothing.
    calls: list = []
    again = run_plan(plan, log=lambda _: None, executors=_fake_executors(calls))
    assert calls == [] and set(again.values()) == {"done"}
    # A finished run is never reused with other settings.
    overrides["train"]["epochs"] = 2
    other = build_plan(out, data, segs, ["controls"], overrides=overrides)
    with pytest.raises(ValueError, match="--epochs 1 there, 2 in the plan"):
        run_plan(other, log=lambda _: None, executors=_fake_executors(calls))


def test_config_file_and_run_checks(sun, tmp_path, capsys) -> None:
    cfg = tmp_path / "reproduce.yaml"
    cfg.write_text(
        f"data: {sun['data']}\nout: {tmp_path / 'paper'}\ndformer_checkpoint: {sun['dformer']}\n"
        "experiments: [recovery]\nval_split: test\n"
    )
    script = _script(capsys, ["reproduce", "--config", str(cfg), "--print"])
    (runs, steps), _ = _header(script)
    assert runs == 3 and steps == 300 * (40 // 32)  # no validation carve: all 40 images
    assert "--val-split test" in script and "--method recovery" in script
    assert main(["reproduce", "--print", "--experiments", "tables"]) == 2
    assert "unknown experiment 'tables'" in capsys.readouterr().err
    assert main(["reproduce", "--dformer-checkpoint", str(sun["dformer"])]) == 2
    assert "needs --data and --out" in capsys.readouterr().err


def test_dformerv2_joins_main_and_controls_only_when_its_file_is_given(sun, tmp_path, capsys):
    """Beyond the paper: ``--dformerv2-checkpoint`` adds DFormerv2-B to the experiments whose
    files list ``dformerv2`` (main, controls), not to Recovery or the ablations (DFormer only)."""
    base = _script(capsys, _argv(sun, tmp_path, "--print"))
    assert "dformerv2_base" not in base
    v2 = tmp_path / "DFormerv2_Base_SUNRGBD.pth"
    v2.write_bytes(b"not a real checkpoint")
    script = _script(capsys, _argv(sun, tmp_path, "--print", "--dformerv2-checkpoint", str(v2)))
    (runs, _), _ = _header(script)
    (base_runs, _), _ = _header(base)
    # GT, zeros, DA2 x2, Metric3Dv2, GeomPrompt training + eval, four controls
    assert runs == base_runs + 11
    lines = [c for c in script.splitlines() if "--segmenter dformerv2_base" in c]
    assert lines and all(f"--segmenter-checkpoint {v2}" in c for c in lines)
    sources = {_parse(c.lstrip("# "))[1].depth_source for c in lines if " eval " in c}
    assert sources == {"gt", "zeros", "da2", "da2-metric-indoor", "metric3d", "geomprompt",
                       "luminance", "laplacian", "scharr", "canny"}  # fmt: skip
    assert not any(" sweep " in c or "--method recovery" in c for c in lines)


def _worker_call(run, state) -> None:
    """A fake run for worker processes (module-level, so it pickles): writes what marks the
    run finished and appends when and where it ran to ``$GP_TEST_CALLS``."""
    start = time.time()
    time.sleep(0.2)
    write_finished(run)
    line = {"name": run.name, "state": state, "pid": os.getpid(), "start": start}
    with open(os.environ["GP_TEST_CALLS"], "a") as f:
        f.write(json.dumps({**line, "end": time.time()}) + "\n")


def _interrupted_plan(sun, out: Path):
    segs = paper_segmenters({"dformer": str(sun["dformer"])})  # no GeminiFusion file
    plan = build_plan(out, sun["data"], segs, ["main", "recovery"], report=False)
    interrupted = plan.get(f"runs/{DFORMER}/recovery").path
    (interrupted / "last").mkdir(parents=True)
    (interrupted / "last" / "trainer_state.pt").write_bytes(b"")
    return plan


def test_runner_runs_the_plan_on_worker_processes(sun, tmp_path, monkeypatch) -> None:
    """``--jobs 2``: the same statuses as one after the other, every run in a worker process
    after the runs it needs, the interrupted training resumed, nothing run a second time."""
    calls = tmp_path / "calls.jsonl"
    monkeypatch.setenv("GP_TEST_CALLS", str(calls))
    workers = {kind: _worker_call for kind in ("train", "eval", "sweep")}
    one = run_plan(_interrupted_plan(sun, tmp_path / "one"), log=lambda _: None, executors=workers)
    calls.unlink()
    plan = _interrupted_plan(sun, tmp_path / "two")
    lines: list[str] = []
    status = run_plan(plan, jobs=2, log=lines.append, executors=workers)
    assert status == one
    assert status[f"results/{GEMINI}/gt.json"] == "skipped: needs --geminifusion-checkpoint"
    assert "[reproduce] running 6 jobs on 2 worker processes" in lines
    ran = {c["name"]: c for c in map(json.loads, calls.read_text().splitlines())}
    assert sorted(ran) == sorted(name for name, s in status.items() if s == "ran")
    assert len(ran) == 6 and ran[f"runs/{DFORMER}/recovery"]["state"] == "resume"
    assert os.getpid() not in {c["pid"] for c in ran.values()}
    for name, call in ran.items():
        for need in plan.get(name).needs:
            assert call["start"] >= ran[need]["end"], (name, need)
    calls.unlink()
    again = run_plan(plan, jobs=2, log=lambda _: None, executors=workers)
    assert not calls.exists() and {v for v in again.values() if not v.startswith("skipped")} == {
        "done"
    }


def test_one_executor_runs_reproduce_and_demo(capsys) -> None:
    """Both commands run their plans with :func:`geomprompt.jobs.run_jobs`; it skips what needs
    a skipped job, reuses what its caller found finished, and ``--jobs`` is in the help."""
    import importlib.util

    import geomprompt.demo.run
    import geomprompt.reproduce.runner

    assert geomprompt.reproduce.runner.run_jobs is run_jobs is geomprompt.demo.run.run_jobs
    assert importlib.util.find_spec("geomprompt.demo.scheduler") is None
    jobs = [
        Job("a", operator.add, (1, 1), skip="needs --x"),
        Job("b", operator.add, (2, 2), needs=("a",)),
        Job("c", operator.add, (3, 3), finished="OUT/c"),
        Job("d", operator.add, (4, 4), needs=("c",), note="adding"),
    ]
    lines: list[str] = []
    done = run_jobs(jobs, Execution(log=lines.append, prefix="reproduce"))
    assert {k: (o.status, o.result, o.why) for k, o in done.items()} == {
        "a": ("skipped", None, "needs --x"),
        "b": ("skipped", None, "needs a"),
        "c": ("reused", None, "OUT/c"),
        "d": ("ran", 8, ""),
    }
    assert lines[:4] == [
        "[reproduce] a: skipped, needs --x",
        "[reproduce] b: skipped, needs a",
        "[reproduce] c: reused (finished in an earlier run; OUT/c)",
        "[reproduce] d: adding",
    ]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["reproduce", "--help"])
    assert re.search(r"--jobs JOBS\s+runs at a time", capsys.readouterr().out)
    assert main(["reproduce", "--print", "--jobs", "0"]) == 2
    assert "--jobs must be at least 1" in capsys.readouterr().err


def test_finished_eval_and_sweep_made_with_other_settings_are_refused(sun, tmp_path) -> None:
    # sabotage: _differences comparing only training runs (`run.kind != "train"`) reused the
    # evaluation made with seed 5 silently
    import dataclasses

    from geomprompt.config import write_config

    segs = paper_segmenters({"dformer": str(sun["dformer"])})
    plan = build_plan(tmp_path, sun["data"], segs, ["main", "recovery"], report=False)
    names = {}
    for r in plan.runs:
        if r.kind in ("eval", "sweep") and r.runnable:
            names.setdefault(r.kind, r.name)
    for kind, field, value, shown in (("eval", "seed", 5, "5"),
                                      ("sweep", "severities", [0.5], "0.5")):  # fmt: skip
        run = plan.get(names[kind])
        done = run.path / "sweep.json" if kind == "sweep" else run.path
        done.parent.mkdir(parents=True, exist_ok=True)
        done.write_text("{}")
        write_config(dataclasses.replace(run.config, **{field: value}), config_path(run))
        with pytest.raises(ValueError, match=re.escape(f"--{field} {shown} there")):
            run_plan(plan, log=lambda _: None, executors=_fake_executors([]))
        write_config(run.config, config_path(run))  # the plan's own settings: reused
    calls: list = []
    status = run_plan(plan, log=lambda _: None, executors=_fake_executors(calls))
    assert status[names["eval"]] == status[names["sweep"]] == "done"
    assert names["eval"] not in {c[0] for c in calls}


@pytest.mark.parametrize("kind", ["train", "train-segmenter"])
def test_run_command_resumes_and_restarts_as_its_state_says(kind, monkeypatch) -> None:
    # sabotage: `resume, force = state == "restart", state == "resume"` restarted the
    # interrupted training (the executors of the other tests get the state, not the flags)
    import geomprompt.reproduce.runner as runner
    import geomprompt.training.cli as train_cli

    seen = []
    for name in ("train_prompt", "train_segmenter"):
        monkeypatch.setattr(
            train_cli, name, lambda cfg, resume, force: seen.append((resume, force))
        )
    for state in ("resume", "restart", "new"):
        runner.run_command(kind, object(), state)
    assert seen == [(True, False), (False, True), (False, False)]
    if kind == "train":  # several processes: torchrun with the flag
        cmds = []
        monkeypatch.setattr(runner.subprocess, "run", lambda cmd, check: cmds.append(cmd))
        monkeypatch.setattr("geomprompt.config.to_flags", lambda cfg: ["--data", "d"])
        for state in ("resume", "restart", "new"):
            runner.run_command(kind, object(), state, nproc_per_node=2)
        assert [c[-1] for c in cmds] == ["--resume", "--force", "d"]


def test_alternatives_plans_the_fine_tunings_and_the_table(sun, tmp_path, capsys) -> None:
    from geomprompt.evaluation.alternatives import AlternativesConfig
    from geomprompt.training.config import SegmenterTrainConfig

    out = tmp_path / "alt"
    script = _script(capsys, _argv(sun, out, "--print", "--experiments", "alternatives"))
    assert "alternatives" in _header(script)[1]
    parsed = []
    for command in commands_of(script):
        words = shlex.split(command)
        args = build_parser().parse_args(words[1:])
        classes = {
            "train": PromptTrainConfig,
            "train-segmenter": SegmenterTrainConfig,
            "alternatives": AlternativesConfig,
        }
        parsed.append(
            (args.command, config_from_args(args, classes.get(args.command, ReportConfig)))
        )
    tunings = {cfg.out: cfg for kind, cfg in parsed if kind == "train-segmenter"}
    trainings = {cfg.out: cfg for kind, cfg in parsed if kind == "train"}
    tables = [cfg for kind, cfg in parsed if kind == "alternatives"]
    assert len(tunings) == 4 and len(tables) == 2  # per segmenter: two fine-tunings, one table
    official = {DFORMER: str(sun["dformer"]), GEMINI: str(sun["gf"])}
    for cfg in tunings.values():
        assert cfg.init_checkpoint == official[cfg.segmenter]  # from the frozen model's weights
    for table in tables:
        assert table.segmenter_checkpoint == official[table.segmenter]
        dropout, rgb_only = tunings[table.dropout_checkpoint], tunings[table.rgb_only_checkpoint]
        assert (dropout.modality_dropout, dropout.depth_input) == (0.5, "gt")
        assert (rgb_only.modality_dropout, rgb_only.depth_input) == (0.0, "zeros")
        assert {dropout.segmenter, rgb_only.segmenter} == {table.segmenter}
        assert trainings[table.prompt_checkpoint].method == "geomprompt"
        assert trainings[table.recovery_checkpoint].method == "recovery"
        assert Path(table.out) == out / "alternatives" / table.segmenter / "alternatives"
    # the table runs after what it reads, and counts as done once it has written its result
    plan = build_plan(out, sun["data"], paper_segmenters(official_keys(sun)), ["alternatives"])
    table = next(r for r in plan if r.kind == "alternatives")
    assert {f"runs/{table.config.segmenter}/{n}" for n in
            ("geomprompt", "recovery", "segmenter-modality_dropout", "segmenter-rgb_only")} == set(table.needs)  # fmt: skip
    assert run_state(table) == "new" and config_path(table) == table.path / "config.yaml"
    table.path.mkdir(parents=True)
    (table.path / "alternatives.json").write_text("{}")
    assert run_state(table) == "done"


def official_keys(sun) -> dict[str, str]:
    return {"dformer": str(sun["dformer"]), "geminifusion": str(sun["gf"])}


def test_encoder_weights_reach_every_prompt_training(sun, tmp_path, capsys) -> None:
    # sabotage: the "encoder_weights" entry of the train overrides left out: no line had it
    weights = tmp_path / "vit_small_patch16_224.pth"
    argv = _argv(sun, tmp_path, "--print", "--encoder-weights", str(weights))
    script = _script(capsys, argv).splitlines()
    lines = [line for line in script if "geomprompt train " in line]
    assert lines and all(f"--encoder-weights {weights}" in line for line in lines)
    trained = [_parse(line)[1] for line in lines]
    assert {c.method for c in trained} == {"geomprompt", "recovery"}
    segmenters = [line for line in script if "train-segmenter" in line]
    assert all("--encoder-weights" not in line for line in segmenters)

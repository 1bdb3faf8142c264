"""``geomprompt demo --quick`` end to end (the integration test of the whole package), and the
demo's parts: its plan (the paper's plan at demo scale), its job graph and scheduler, its CLI.

The end-to-end test checks the direction of the paper's comparisons (not the time, not the full
demo's margins).
"""

import dataclasses
import json
import shlex
import time
from pathlib import Path

import pytest

from geomprompt.cluster.executors import Pool
from geomprompt.demo import DEPTH_SOURCES, FULL, QUICK, SEGMENTERS, DemoPlan, run_demo
from geomprompt.demo.plan import (
    SWEEP_CORRUPTIONS,
    SWEEP_SEVERITIES,
    build_demo_plan,
)
from geomprompt.jobs import Execution, Job, check_jobs, run_jobs


def _parse_commands(commands):
    """Every command is one the CLI accepts (argparse exits, failing the test, on a bad flag)."""
    from geomprompt.cli import build_parser

    parser = build_parser()
    for command in commands:
        words = shlex.split(command)
        assert words[0] == "geomprompt", command
        parser.parse_args(words[1:])


#: The quick plan, smaller (the suite runs on two cores), on DFormer-Tiny: 140 s here. Seed 0,
#: fp32 (2-core AMD EPYC, 2026-12-17): GT 15.5 / zeros 8.6 / GeomPrompt 12.3 mIoU, Recovery's
#: gain at severity 0.9 +0.97 (quantize), +0.98 (dropout), -0.17 (noise). At these sizes
#: GeminiFusion-B0's GeomPrompt does not reliably beat zeros (9.4 vs 9.8 with 160 scenes), so
#: the second family runs the pipeline on a tiny plan below, for its structure only.
TEST_PLAN = dataclasses.replace(
    QUICK, n_train=160, n_test=32, prompt_epochs=2, seg_epochs=4, alternatives=False
)
#: Every step at the smallest size that runs (structure, not numbers).
TINY_PLAN = DemoPlan(
    n_train=8, n_test=4, size=(64, 64), seg_epochs=1, prompt_epochs=1, recovery_epochs=1,
    batch_size=4, seg_batch_size=4, precision="fp32", sequences=4, sequence_frames=3,
)  # fmt: skip
#: Per segmenter besides its evaluations: train-segmenter, GeomPrompt, Recovery, the sweep, the
#: two fine-tunings of the alternatives and their table.
PER_SEGMENTER = 3 + 1 + 3


@pytest.mark.slow
def test_demo_end_to_end_shows_the_papers_directions(tmp_path, fake_health_latency):
    # the routing step's latency is a stand-in (stream-eval measures it in test_routing_cli)
    out = tmp_path / "demo"
    results = run_demo(out, quick=True, seed=0, plan=TEST_PLAN, segmenters=("dformer_tiny",))
    seg = results["segmenters"]["dformer_tiny"]
    assert seg["stream"]["health_cost"]["paper_geomprompt"] == fake_health_latency["ratio"]
    s = {k: v["miou"] for k, v in seg["depth_sources"].items()}
    assert set(s) == set(DEPTH_SOURCES)
    assert all(0.0 <= v <= 100.0 for v in s.values())
    assert s["gt"] > s["zeros"] + 3, s
    assert s["geomprompt"] > s["zeros"] + 1, s
    controls = [v for k, v in s.items() if k not in ("gt", "zeros", "geomprompt")]
    assert len(controls) == 4 and s["geomprompt"] > max(controls), s
    # Recovery trains for two epochs: over the three corruptions at severity 0.9 it must
    # repair more than it breaks.
    gains = [
        r["recovery_miou"] - r["broken_miou"] for r in seg["robustness"] if r["severity"] == 0.9
    ]
    assert len(gains) == 3 and sum(gains) / len(gains) > 0, gains


def test_demo_of_both_families_writes_every_output(tmp_path, fake_health_latency):
    # the routing step's latency is a stand-in (stream-eval measures it in test_routing_cli)
    out = tmp_path / "demo"
    results = run_demo(out, seed=0, plan=TINY_PLAN, device="cpu")
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["segmenters"].keys() == results["segmenters"].keys()
    assert set(on_disk["segmenters"]) == set(SEGMENTERS) == {"dformer_tiny", "geminifusion_mit_b0"}
    assert set(on_disk) == {"segmenters", "plan", "seed", "data", "seconds", "timings", "commands"}
    report = (out / "report.md").read_text()
    assert "Table 1" in report and "geomprompt train" in report and "![" in report
    assert "DFormer-T" in report and "GeminiFusion" in report
    for name, seg in on_disk["segmenters"].items():
        assert set(seg["depth_sources"]) == set(DEPTH_SOURCES)
        rows = seg["robustness"]
        assert {(r["corruption"], r["severity"]) for r in rows} == {
            (c, v) for c in SWEEP_CORRUPTIONS for v in SWEEP_SEVERITIES
        }
        assert (out / "sweeps" / name / "robustness" / "robustness.png").is_file()
        assert (out / "stream" / name / "stream.json").is_file()
        assert seg["stream"]["health_cost"]["paper_geomprompt"] == fake_health_latency["ratio"]
    assert on_disk["seconds"] > 0
    assert "## The alternatives" in report and "the last depth frame judged good" in report
    for name, seg in on_disk["segmenters"].items():
        alt = seg["alternatives"]
        assert set(alt["rows"]) == {
            "sensor", "zeros", "geomprompt", "recovery", "auto", "modality_dropout", "rgb_only",
            "hold",
        }  # fmt: skip
        assert (
            alt["conditions"][:2] == ["clean", "missing"] and alt["conditions"][-1] == "sequences"
        )
        assert alt["rows"]["modality_dropout"]["changes_deployed_model"] is True
        assert (
            alt["summary"]
            and (out / "alternatives" / name / "alternatives" / "alternatives.md").is_file()
        )
        tuned = json.loads(
            (
                out / "runs" / name / "segmenter-modality_dropout" / "best" / "config.json"
            ).read_text()
        )
        assert tuned["modality_dropout"] == 0.5 and tuned["init_checkpoint"].endswith(
            f"{name}/segmenter"
        )
    # synth (scenes, sequences), then per segmenter: its commands and its evaluations
    assert len(on_disk["commands"]) == 2 + 2 * (PER_SEGMENTER + len(DEPTH_SOURCES))
    _parse_commands(on_disk["commands"])
    assert any(" --method geomprompt " in c for c in on_disk["commands"])
    assert any(c.startswith("geomprompt sweep ") and "--recovery-checkpoint" in c
               for c in on_disk["commands"])  # fmt: skip


def test_demo_plan_is_the_papers_plan_at_demo_scale(tmp_path):
    demo = build_demo_plan(QUICK, tmp_path, tmp_path / "data")
    for name in SEGMENTERS:
        assert set(demo.evaluated(name)) == set(DEPTH_SOURCES)
        trains = {r.config.method: r for r in demo.of(name, "train")}
        assert set(trains) == {"geomprompt", "recovery"}
        assert trains["geomprompt"].config.epochs == QUICK.prompt_epochs
        assert trains["recovery"].config.epochs == QUICK.recovery_epochs
        for run in demo.of(name):
            if run.kind == "train-segmenter":  # the alternatives' fine-tunings start from it
                assert run.config.init_checkpoint == demo.segmenters[name].out
            else:
                assert run.config.segmenter_checkpoint == demo.segmenters[name].out
            if run.kind != "alternatives":
                assert run.config.workers == 0  # the jobs read their images in-process
        (sweep,) = demo.of(name, "sweep")
        assert sweep.config.corruptions == list(SWEEP_CORRUPTIONS)
        assert sweep.config.severities == list(SWEEP_SEVERITIES)
        assert sweep.config.recovery_checkpoint == trains["recovery"].config.out
        gp = next(r for r in demo.of(name, "eval") if r.config.depth_source == "geomprompt")
        assert gp.config.prompt_checkpoint == trains["geomprompt"].config.out
    scale = {n: next(r for r in demo.of(n, "train") if r.config.method == "geomprompt").config
             for n in SEGMENTERS}  # fmt: skip
    assert scale["geminifusion_mit_b0"].input_scale == 2
    assert scale["geminifusion_mit_b0"].image_size == 2 * max(QUICK.size)
    assert scale["dformer_tiny"].input_scale == 1
    assert demo.segmenters["dformer_tiny"].decoder_channels == 128


def test_the_alternatives_can_be_left_out(tmp_path):
    kinds = {r.kind for r in build_demo_plan(QUICK, tmp_path, "data").runs}
    assert {"train-segmenter", "alternatives"} <= kinds
    without = build_demo_plan(dataclasses.replace(QUICK, alternatives=False), tmp_path, "data")
    assert {r.kind for r in without.runs} == {"train", "eval", "sweep"}


def test_recovery_trains_at_its_own_learning_rates(tmp_path):
    """GeomPrompt keeps the plan's rates; Recovery (a few epochs from the identity) gets its own."""
    for plan in (FULL, QUICK):
        demo = build_demo_plan(plan, tmp_path, "data")
        trains = {r.config.method: r.config for r in demo.of("dformer_tiny", "train")}
        prompt, recovery = trains["geomprompt"], trains["recovery"]
        assert (prompt.lr_encoder, prompt.lr_decoder) == (plan.lr_encoder, plan.lr_decoder)
        assert (recovery.lr_encoder, recovery.lr_decoder) == (
            plan.recovery_lr_encoder,
            plan.recovery_lr_decoder,
        )
        assert recovery.lr_decoder > prompt.lr_decoder
        assert (recovery.use_adapter, recovery.p_clean, recovery.keep_weight) == (True, 0.2, 0)
        # GeminiFusion's Recovery: no adapter after the bounded correction, clean depth kept
        trains = {r.config.method: r.config for r in demo.of("geminifusion_mit_b0", "train")}
        gf = trains["recovery"]
        assert (gf.use_adapter, gf.p_clean, gf.keep_weight) == (False, 0.2, 20.0)
        assert trains["recovery"].use_lowpass and trains["geomprompt"].use_adapter


def test_commands_use_the_new_flags_and_parse(tmp_path):
    demo = build_demo_plan(QUICK, tmp_path, tmp_path / "data", device="cpu")
    commands = [c for n in SEGMENTERS for c in demo.commands(n)]
    assert len(commands) == 2 * (PER_SEGMENTER + len(DEPTH_SOURCES))
    _parse_commands(commands)
    text = "\n".join(commands)
    assert "--output" not in text and "--amp" not in text and "--method prompt " not in text
    assert "--method geomprompt" in text and "--method recovery" in text
    assert "--precision bf16" in text and "--device cpu" in text
    evals = [c for c in commands if c.startswith("geomprompt eval ")]
    assert len(evals) == 2 * len(DEPTH_SOURCES) and all(" --out " in c for c in evals)
    sweeps = [c for c in commands if c.startswith("geomprompt sweep ")]
    assert all("--recovery-checkpoint" in c and "--prompt-checkpoint" not in c for c in sweeps)


def test_device_is_passed_to_every_run(tmp_path):
    demo = build_demo_plan(QUICK, tmp_path, "data", device="cuda:1")
    assert all(r.config.device == "cuda:1" for r in demo.runs)
    assert all(c.device == "cuda:1" for c in demo.segmenters.values())
    assert all(r.config.device == "auto" for r in build_demo_plan(QUICK, tmp_path, "data").runs)


def test_demo_jobs_wait_for_what_they_need_and_the_sweep_is_split(tmp_path):
    from geomprompt.demo.run import _jobs, with_routing_jobs

    demo = build_demo_plan(QUICK, tmp_path, "data")
    jobs = with_routing_jobs(_jobs(demo, SEGMENTERS), demo, SEGMENTERS, tmp_path, None)
    check_jobs(jobs)
    keys = {j.key for j in jobs}
    per_segmenter = PER_SEGMENTER + len(DEPTH_SOURCES) + len(SWEEP_CORRUPTIONS)  # routing too
    assert len(jobs) == 2 * per_segmenter
    for name in SEGMENTERS:
        assert {f"{name}/sweep:{c}" for c in SWEEP_CORRUPTIONS} <= keys
        needs = {j.key: j.needs for j in jobs}
        assert f"{name}/train-segmenter" in needs[f"{name}/geomprompt"]
        assert f"{name}/geomprompt" in needs[f"{name}/eval-geomprompt"]
        assert f"{name}/recovery" in needs[f"{name}/sweep:quantize"]
        part = next(j for j in jobs if j.key == f"{name}/sweep:noise").args[1]
        assert part.corruptions == ["noise"] and part.figure is False
        table = needs[f"{name}/alternatives"]
        assert {f"{name}/{k}" for k in ("segmenter-modality_dropout", "segmenter-rgb_only",
                                        "geomprompt", "recovery", "routing")} <= set(table)  # fmt: skip
        assert f"{name}/train-segmenter" in needs[f"{name}/segmenter-rgb_only"]
    # priority: segmenter trainings, then GeomPrompt, then Recovery trainings, then evaluations,
    # sweeps, the alternatives table
    first = [j.key.split("/", 1)[1].split(":")[0] for j in jobs]
    ranks = [("train-segmenter", "segmenter-"), ("geomprompt",), ("recovery",), ("eval",),
             ("routing", "sweep"), ("alternatives",)]  # fmt: skip
    order = [next(i for i, r in enumerate(ranks) if k.startswith(r)) for k in first]
    assert order == sorted(order)


def test_scheduler_runs_every_job_once_after_its_needs():
    calls: list[str] = []

    def record(key):
        calls.append(key)
        return key.upper()

    jobs = [
        Job("c", record, ("c",), needs=("a", "b")),
        Job("a", record, ("a",)),
        Job("b", record, ("b",), needs=("a",)),
        Job("d", record, ("d",)),
    ]
    done = run_jobs(jobs, Execution(log=lambda _: None))
    assert {k: o.result for k, o in done.items()} == {"a": "A", "b": "B", "c": "C", "d": "D"}
    assert {o.status for o in done.values()} == {"ran"}
    assert calls == ["a", "b", "c", "d"]  # the first ready job in list order goes first


def _after(folder: str, need: str, key: str, value: int) -> int:
    """A job that reads what the job it needs wrote (an error when that is not there yet)."""
    time.sleep(0.2)  # long enough for a job started too early to be seen
    if need and not (Path(folder) / need).is_file():
        raise RuntimeError(f"{key} started before {need} had finished")
    (Path(folder) / key).write_text(str(value))
    return value


def test_scheduler_process_pool_starts_each_job_after_its_needs(tmp_path):
    """On two worker processes, listed last first: each job of the chain reads its need's
    output, so one started before its need has finished fails."""
    chain = [
        Job(f"j{i}", _after, (str(tmp_path), f"j{i - 1}" if i else "", f"j{i}", 10 * i),
            needs=(f"j{i - 1}",) if i else ())
        for i in range(3)
    ]  # fmt: skip
    jobs = [*reversed(chain), Job("free", _after, (str(tmp_path), "", "free", 3))]
    with Pool(2) as pool:
        done = run_jobs(jobs, Execution(log=lambda _: None, executor=pool))
    assert {k: (o.status, o.result, o.why) for k, o in done.items()} == {
        "j2": ("ran", 20, ""), "j1": ("ran", 10, ""), "j0": ("ran", 0, ""), "free": ("ran", 3, "")
    }  # fmt: skip


def _fails_while(flag: str, value: int) -> int:
    if Path(flag).exists():
        raise RuntimeError("planted failure")
    return value


def test_records_of_jobs_that_are_not_reused_are_deleted(tmp_path):
    """A job whose need changed loses its record, also when it then fails: else the next run
    would reuse it although it never ran after its need's new output."""
    records, flag = tmp_path / "records", tmp_path / "fail"
    quiet = Execution(records=records, log=lambda _: None)

    def plan(a: int) -> list[Job]:
        return [Job("a", _fails_while, (str(tmp_path / "never"), a)),
                Job("b", _fails_while, (str(flag), 2), needs=("a",))]  # fmt: skip

    assert {o.status for o in run_jobs(plan(1), quiet).values()} == {"ran"}
    flag.write_text("")
    changed = run_jobs(plan(5), quiet)  # a changed: b runs again, and fails
    assert (changed["a"].status, changed["b"].status) == ("ran", "failed")
    assert changed["b"].why == "RuntimeError: planted failure"
    flag.unlink()
    again = run_jobs(plan(5), quiet)
    assert (again["a"].status, again["b"].status) == ("reused", "ran")


def test_scheduler_rejects_bad_graphs():
    with pytest.raises(ValueError, match="twice"):
        check_jobs([Job("a", print), Job("a", print)])
    with pytest.raises(ValueError, match="not jobs"):
        check_jobs([Job("a", print, needs=("zz",))])
    with pytest.raises(ValueError, match="wait on each other"):
        check_jobs([Job("a", print, needs=("b",)), Job("b", print, needs=("a",))])


def test_demo_command_flags(capsys):
    from geomprompt.cli import build_parser
    from geomprompt.config import config_from_args
    from geomprompt.demo.cli import DemoConfig

    parser = build_parser()
    args = parser.parse_args(["demo", "--out", "demo_out", "--quick", "--device", "cpu"])
    cfg = config_from_args(args, DemoConfig)
    assert (cfg.out, cfg.quick, cfg.seed, cfg.device, cfg.sequential) == (
        "demo_out", True, 0, "cpu", False
    )  # fmt: skip
    # --out is required (no default folder)
    with pytest.raises(ValueError, match="--out is required"):
        config_from_args(parser.parse_args(["demo", "--quick"]), DemoConfig)
    assert not hasattr(cfg, "workers")  # the jobs are the parallelism


def test_segmenters_flag_takes_any_registered_segmenter(tmp_path):
    """``--segmenters`` adds DFormerv2 (the third family) to the same plan; bad names are named."""
    from geomprompt.cli import build_parser
    from geomprompt.config import config_from_args
    from geomprompt.demo.cli import DemoConfig
    from geomprompt.demo.plan import check_segmenters

    args = build_parser().parse_args(
        ["demo", "--out", str(tmp_path), "--segmenters", "dformer_tiny,dformerv2_tiny"]
    )
    cfg = config_from_args(args, DemoConfig)
    assert cfg.segmenters == ["dformer_tiny", "dformerv2_tiny"]
    assert config_from_args(
        build_parser().parse_args(["demo", "--out", str(tmp_path)]), DemoConfig
    ).segmenters == list(SEGMENTERS)
    demo = build_demo_plan(QUICK, tmp_path, "data", segmenters=("dformerv2_tiny",))
    assert set(demo.segmenters) == {"dformerv2_tiny"}
    assert set(demo.evaluated("dformerv2_tiny")) == set(DEPTH_SOURCES)
    assert {r.config.method for r in demo.of("dformerv2_tiny", "train")} == {
        "geomprompt",
        "recovery",
    }
    assert len(demo.of("dformerv2_tiny", "sweep")) == 1
    assert demo.segmenters["dformerv2_tiny"].decoder_channels == 128
    assert demo.segmenters["dformerv2_tiny"].depth_prior_weight == 10.0
    assert "--depth-prior-weight 10.0" in demo.commands("dformerv2_tiny")[0]
    assert all(r.config.segmenter == "dformerv2_tiny" for r in demo.runs)
    _parse_commands(demo.commands("dformerv2_tiny"))
    for bad, match in (
        (("dformer_tiny", "dformerv3"), "'dformerv3' is not a registered.*dformerv2_tiny"),
        (("geomprompt_vits16",), "not a registered frozen segmenter"),
        (("dformer_tiny", "dformer_tiny"), "twice"),
        ((), "empty"),
    ):
        with pytest.raises(ValueError, match=match):
            check_segmenters(bad)
    with pytest.raises(ValueError, match="dformerv3"):
        build_demo_plan(QUICK, tmp_path, "data", segmenters=("dformerv3",))


def test_demo_runs_fp32_on_a_cpu_without_bf16_hardware(monkeypatch):
    """bf16 is emulated (about 10x slower) where the CPU lacks AVX512-BF16/AMX: the demo falls
    back to fp32 there, keeps bf16 where the CPU has it and on CUDA."""
    import torch

    from geomprompt import runtime
    from geomprompt.demo.run import demo_precision

    assert QUICK.precision == FULL.precision == "bf16"
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: False)
    assert demo_precision(QUICK, torch.device("cpu")).precision == "fp32"
    assert demo_precision(QUICK, torch.device("cpu")).n_train == QUICK.n_train
    assert demo_precision(QUICK, torch.device("cuda")).precision == "bf16"
    with pytest.warns(UserWarning, match="emulated"):
        runtime.autocast(torch.device("cpu"), "bf16")
    monkeypatch.setattr(runtime, "cpu_has_bf16", lambda: True)
    assert demo_precision(QUICK, torch.device("cpu")).precision == "bf16"

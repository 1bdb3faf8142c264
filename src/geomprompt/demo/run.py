"""Running the demo: data, the job graph of its plan, the report.

Jobs (one per run of :func:`~geomprompt.demo.plan.build_demo_plan`, each on a one-thread worker
process, run by :func:`geomprompt.jobs.run_jobs`, the executor of ``geomprompt reproduce``): per
segmenter ``train-segmenter``; then its GeomPrompt and Recovery trainings and the two
fine-tunings of the alternatives (modality dropout, RGB-only); after GeomPrompt every
evaluation; after Recovery the sweep, as one job per corruption so that every core stays busy to
the end. The whole sweep is then run once more here: it finds every cell cached and writes
``sweep.json``, ``sweep.csv`` and ``robustness.png`` as ``geomprompt sweep`` does. Per
segmenter, the routing step (:mod:`geomprompt.demo.routing`): ``fit-router`` on validation
scenes, then ``stream-eval`` on the test split, whose table and figure go into the report. Last,
per segmenter, ``geomprompt alternatives``: every way to handle failing depth on clean, missing
and degraded depth, and the last-good-depth hold on generated sequences.

A demo run again with the same ``out`` resumes: the generated scenes are reused when
``data/config.yaml`` holds the same settings, and every job finished by the earlier run with
the same config is reused from its record in ``out/jobs/`` (see :mod:`geomprompt.jobs`); the
rest run again.
"""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geomprompt.cluster.options import ClusterConfig
from geomprompt.demo.plan import (
    _LOADER_WORKERS,
    FULL,
    QUICK,
    SEGMENTERS,
    SWEEP_CORRUPTIONS,
    DemoPlan,
    DemoRuns,
    build_demo_plan,
    command,
)
from geomprompt.jobs import Execution, Job, Outcome, run_jobs

__all__ = ["run_demo"]

#: Start order among ready jobs: the long trainings first, the short sweep jobs, then the
#: alternatives table (it reads every training and the router) last.
_PRIORITY = {
    "train-segmenter": 0, "geomprompt": 1, "recovery": 2, "eval": 3, "sweep": 4, "alternatives": 5
}  # fmt: skip


def run_demo(
    out: str | os.PathLike,
    quick: bool = False,
    seed: int = 0,
    data: str | os.PathLike | None = None,
    device: str = "auto",
    sequential: bool = False,
    segmenters: tuple[str, ...] = SEGMENTERS,
    plan: DemoPlan | None = None,
    cluster: ClusterConfig | None = None,
    warm_start_epochs: int | None = None,
) -> dict[str, Any]:
    """Run the demo into ``out``; returns what ``results.json`` holds.

    Args:
        out: output folder (``data/``, ``runs/``, ``results/``, ``sweeps/``, ``figures/``,
            ``data_val/``, ``stream/``, ``jobs/``, ``report.md``, ``results.json``).
        quick: the :data:`QUICK` plan instead of :data:`FULL`.
        seed: seed of the generated data and of every training (evaluation draws use the
            evaluation commands' default seed, the authors').
        data: a dataset in the SUN RGB-D layout instead of generated scenes.
        device: ``auto`` (a GPU when there is one), ``cpu``, ``cuda`` or ``cuda:N``: every job's.
        sequential: run the jobs one after the other in this process.
        segmenters: registered segmenter names (default: :data:`SEGMENTERS`).
        plan: sizes and schedules (default: :data:`QUICK` or :data:`FULL`).
        cluster: where the jobs run (default: this machine); their submitit folders are under
            ``out/jobs/``. Checked, with what its executor needs here, before any work.
        warm_start_epochs: overrides ``plan.warm_start_epochs`` (``None``: the plan's): the
            epochs of the one warm-start encoder every prompt module starts from (0: none).
    """
    from geomprompt.cluster.executors import plan_executor
    from geomprompt.extras import figures_available

    plan = plan or (QUICK if quick else FULL)
    if warm_start_epochs is not None:
        plan = dataclasses.replace(plan, warm_start_epochs=warm_start_epochs)
    check_demo_inputs(out, data)
    figures = figures_available("geomprompt demo")
    cluster = cluster or ClusterConfig()
    processes = 0 if sequential else (os.cpu_count() or 1)
    executor = plan_executor(cluster, Path(out) / "jobs", max(1, processes), Execution().say)
    with executor as where:  # checked before any work; waits for its workers at the end
        return _run_demo(out, quick, seed, data, device, segmenters, plan, where, figures)


def _run_demo(
    out: str | os.PathLike,
    quick: bool,
    seed: int,
    data: str | os.PathLike | None,
    device: str,
    segmenters: tuple[str, ...],
    plan: DemoPlan,
    executor: Any,
    figures: bool = True,
) -> dict[str, Any]:
    """:func:`run_demo` with its jobs on ``executor`` (``figures``: matplotlib is there)."""
    from geomprompt import runtime

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    where = runtime.resolve_device(device)  # fails early when CUDA is asked for and absent
    plan = demo_precision(plan, where)
    t0 = time.time()
    print(f"[demo] {'quick' if quick else 'full'} plan on {where}: {dataclasses.asdict(plan)}")
    made = _Collected()
    generated = data is None
    if data is None:
        data = out / "data"
        made.commands.append(_timed(made.timings, "synth", _synth, data, plan, seed))
    demo = build_demo_plan(plan, out, str(data), seed, device, segmenters, generated)
    val_data, first = None, []
    if generated:  # fresh validation scenes for fit-router (routing, per frame)
        from geomprompt.demo.routing import sequence_scenes, validation_scenes

        args = (out, tuple(plan.size), 2 * plan.n_test, seed)
        val_data, cmd = _timed(made.timings, "synth-validation", validation_scenes, *args)
        first.append(cmd)
        if plan.alternatives:  # the last-good-depth hold runs on generated sequences
            args = (out, plan, seed)
            made.commands.append(_timed(made.timings, "synth-sequences", sequence_scenes, *args))
    jobs = _jobs(demo, segmenters)
    jobs = with_routing_jobs(jobs, demo, segmenters, out, val_data, device, figures)
    execution = Execution(records=out / "jobs", executor=executor)
    done = run_jobs(jobs, execution)  # reuses finished jobs
    failed = [f"{k}: {o.why}" for k, o in done.items() if o.status in ("failed", "skipped")]
    if failed:
        raise RuntimeError("demo jobs did not finish (rerun to go on):\n  " + "\n  ".join(failed))
    results: dict[str, Any] = {"segmenters": made.segmenters, "plan": dataclasses.asdict(plan)}
    results.update(seed=seed, data=str(data))
    _collect(made, demo, segmenters, done, first, figures)
    results.update(seconds=round(time.time() - t0, 1), timings=made.timings)
    results["commands"] = made.commands
    from geomprompt.demo.report import summary_lines, write_demo_report
    from geomprompt.utils import write_json

    write_demo_report(out, results, made.all_results, str(where), made.streams, made.alternatives,
                      figures)  # fmt: skip
    write_json(out / "results.json", results)
    print("\n".join(summary_lines(results, made.all_results)))
    print(f"[demo] wrote {out / 'report.md'} and {out / 'results.json'} in {results['seconds']} s")
    return results


@dataclass
class _Collected:
    """What the demo gathers for ``results.json`` and the report, in the order it gathers it."""

    segmenters: dict[str, Any] = field(default_factory=dict)
    all_results: list[dict[str, Any]] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    commands: list[str] = field(default_factory=list)
    streams: list[dict[str, Any]] = field(default_factory=list)
    alternatives: list[dict[str, Any]] = field(default_factory=list)


def _timed(timings: dict[str, float], key: str, fn: Any, *args: Any) -> Any:
    """``fn(*args)``, its seconds written to ``timings[key]``."""
    start = time.time()
    value = fn(*args)
    timings[key] = round(time.time() - start, 1)
    return value


def _collect(
    made: _Collected,
    demo: DemoRuns,
    segmenters: tuple[str, ...],
    done: dict[str, Outcome],
    first: list[str],
    figures: bool = True,
) -> None:
    """Add each segmenter's timings, summary, results, commands and stream to ``made`` (its
    whole sweep is read back from the cells its jobs left; ``figures``: with its figure)."""
    from geomprompt.demo.routing import alternatives_summary, stream_summary

    if WARM_START_JOB in done:  # the one encoder every prompt module started from
        made.timings.update(done[WARM_START_JOB].result["timings"])
        made.commands.append(command("pretrain-encoder", demo.warm_start))
    for name in segmenters:
        for key, outcome in done.items():
            if key.startswith(f"{name}/"):
                made.timings.update(outcome.result["timings"])
        sweep = dataclasses.replace(demo.of(name, "sweep")[0].config, figure=figures)
        cells = _timed(made.timings, f"{name}/sweep-report", _sweep, sweep)
        evaluated = [done[_key(name, r)].result["result"] for r in demo.of(name, "eval")]
        made.segmenters[name] = _summary(name, evaluated, cells)
        made.all_results += evaluated + cells
        made.commands += demo.commands(name)
    for name in segmenters:
        routing = done[f"{name}/routing"].result
        made.streams.append(routing["result"])
        commands = first + routing["commands"]
        made.segmenters[name]["stream"] = {
            **stream_summary(routing["result"]),
            "commands": commands,
        }
        alternatives = done.get(f"{name}/alternatives")
        if alternatives is not None and alternatives.result is not None:
            made.alternatives.append(alternatives.result["result"])
            made.segmenters[name]["alternatives"] = alternatives_summary(
                alternatives.result["result"]
            )


# ------------------------------------------------------------------------- routing
def with_routing_jobs(
    jobs: list[Job],
    demo: Any,
    segmenters: tuple[str, ...],
    out: str | os.PathLike,
    val_data: str | None,
    device: str = "auto",
    figures: bool = True,
) -> list[Job]:
    """``jobs`` with each segmenter's routing step (:func:`routing_job`): a job once its
    GeomPrompt and Recovery exist, placed before the sweeps (the longest jobs left by then);
    ``figures``: stream-eval draws its figure."""
    jobs = list(jobs)
    first_sweep = next((i for i, j in enumerate(jobs) if "/sweep" in j.key), len(jobs))
    for name in reversed(segmenters):
        fit, stream = _routing_configs(name, demo, out, val_data, device, figures)
        needs = (f"{name}/geomprompt", f"{name}/recovery")
        jobs.insert(first_sweep, Job(f"{name}/routing", routing_job, (fit, stream), needs))
    return jobs


def _routing_configs(
    name: str,
    demo: Any,
    out: str | os.PathLike,
    val_data: str | None,
    device: str = "auto",
    figures: bool = True,
) -> tuple[Any, Any]:
    """The ``fit-router`` and ``stream-eval`` configs of segmenter ``name`` of the demo plan
    ``demo`` (router fitted on ``val_data``, else on scenes carved from train)."""
    from geomprompt.evaluation.routed.config import FitRouterConfig, StreamEvalConfig

    out = Path(out)
    train = {r.config.method: r.config.out for r in demo.of(name, "train")}
    evaluation = demo.of(name, "eval")[0].config
    common = {
        "data": evaluation.data,
        "segmenter": name,
        "segmenter_checkpoint": demo.segmenters[name].out,
        "prompt_checkpoint": train["geomprompt"],
        "recovery_checkpoint": train["recovery"],
        "protocol": evaluation.protocol,
        "device": device,
        "progress": False,
        "workers": _LOADER_WORKERS,
    }
    fit = FitRouterConfig(
        **common,
        val_data=val_data,
        val_split="test" if val_data else "auto",
        passes=1 if val_data else 4,  # 96 fresh scenes, or the few carved from train 4 times
        out=str(out / "runs" / name / "router"),
    )
    stream = StreamEvalConfig(
        **common, router=fit.out, out=str(out / "stream" / name), figure=figures
    )
    return fit, stream


def routing_job(fit: Any, stream: Any) -> dict[str, Any]:
    """One segmenter's routing step as a demo job (one thread): ``fit-router`` then
    ``stream-eval``. Returns ``{"timings", "result" (stream.json's content), "commands"}``."""
    import torch

    from geomprompt.evaluation.routed.fit import fit_router
    from geomprompt.evaluation.routed.stream_eval import run_stream_eval

    torch.set_num_threads(1)
    start = time.time()
    name = fit.segmenter
    print(f"[demo] {name}: fit-router", flush=True)
    fit_router(fit)
    print(f"[demo] {name}: stream-eval", flush=True)
    result = run_stream_eval(stream)
    return {
        "timings": {f"{name}/routing": round(time.time() - start, 1)},
        "result": result,
        "commands": [command("fit-router", fit), command("stream-eval", stream)],
    }


def demo_precision(plan: DemoPlan, device: Any) -> DemoPlan:
    """``plan`` with fp32 instead of bf16 on a CPU that has no bf16 hardware
    (:func:`geomprompt.runtime.cpu_has_bf16`), where bf16 is emulated and about 10x slower.

    The shipped numbers were made with bf16 (AMX); fp32 changes them slightly (another rounding
    of every step), not the comparisons."""
    from geomprompt import runtime

    if plan.precision == "bf16" and device.type == "cpu" and not runtime.cpu_has_bf16():
        print("[demo] this CPU has no bf16 hardware (AVX512-BF16/AMX): the demo runs in fp32")
        return dataclasses.replace(plan, precision="fp32")
    return plan


def check_demo_inputs(out: str | os.PathLike, data: str | os.PathLike | None) -> None:
    """``out`` can be the demo's folder and ``data`` (when given) is a dataset with a train and
    a test split, checked before any job starts (errors name ``--out`` / ``--data``)."""
    from geomprompt import checks
    from geomprompt.data import RGBDDataset

    checks.output_folder("--out", out)
    if data is None:
        return
    try:
        for split in ("train", "test"):
            RGBDDataset(data, split)
    except ValueError as err:
        raise ValueError(f"--data {data}: {err}") from None


def _synth(data: Path, plan: DemoPlan, seed: int) -> str:
    """Generate the scenes as ``geomprompt synth`` does; returns that command."""
    from geomprompt.config import dump_yaml, write_config
    from geomprompt.data.cli import SynthConfig
    from geomprompt.data.synth import generate_dataset
    from geomprompt.utils import parse_hw

    h, w = plan.size
    cfg = SynthConfig(
        out=str(data), train=plan.n_train, test=plan.n_test, size=f"{h}x{w}", seed=seed, jobs=2
    )
    done = data / "config.yaml"  # written last: the scenes of an earlier run are complete
    if done.is_file() and done.read_text() == dump_yaml(cfg):
        print(f"[demo] synth: reused {data} (generated by an earlier run with the same settings)")
        return command("synth", cfg)
    generate_dataset(
        cfg.out, cfg.train, cfg.test, size=parse_hw(cfg.size), seed=cfg.seed, workers=cfg.jobs
    )
    write_config(cfg, data / "config.yaml")
    return command("synth", cfg)


# ------------------------------------------------------------------------------- jobs
def _key(segmenter: str, run: Any) -> str:
    """A run's job key: ``<segmenter>/<what>`` (``geomprompt``, ``recovery``, ``eval-gt``)."""
    if run.kind == "train":
        return f"{segmenter}/{run.config.method}"
    if run.kind == "train-segmenter":
        return f"{segmenter}/{Path(run.name).name}"
    if run.kind == "eval":
        return f"{segmenter}/eval-{Path(run.name).stem}"
    return f"{segmenter}/{run.kind}"


def _jobs(demo: DemoRuns, segmenters: tuple[str, ...]) -> list[Job]:
    """Every run as a job that needs its segmenter's training and the runs it reads."""
    jobs: list[tuple[int, Job]] = []
    warm = (WARM_START_JOB,) if demo.warm_start is not None else ()
    if warm:
        jobs.append((0, Job(WARM_START_JOB, warm_start_job, (demo.warm_start,))))
    for name in segmenters:
        seg = f"{name}/train-segmenter"
        jobs.append((0, Job(seg, run_job, ("train-segmenter", demo.segmenters[name]))))
        by_name = {r.name: _key(name, r) for r in demo.of(name)}
        for run in demo.of(name):
            needs = (seg, *(by_name[n] for n in run.needs))
            if run.kind == "alternatives":  # its auto rows use the routing step's router
                needs = (*needs, f"{name}/routing")
            if run.kind == "train":  # every prompt module starts from the one warm start
                needs = (*needs, *warm)
            rank = _PRIORITY[run.config.method if run.kind == "train" else run.kind]
            if run.kind == "sweep":
                for corruption in run.config.corruptions or SWEEP_CORRUPTIONS:
                    part = dataclasses.replace(run.config, corruptions=[corruption], figure=False)
                    key = f"{_key(name, run)}:{corruption}"
                    jobs.append((rank, Job(key, run_job, ("sweep", part), needs)))
            else:
                jobs.append((rank, Job(_key(name, run), run_job, (run.kind, run.config), needs)))
    return [job for _, job in sorted(jobs, key=lambda item: item[0])]


#: The job key of the demo's warm-start encoder (``DemoPlan.warm_start_epochs``).
WARM_START_JOB = "encoder/pretrain-encoder"


def warm_start_job(cfg: Any) -> dict[str, Any]:
    """``pretrain-encoder`` with ``cfg`` in this process on one thread (replacing what an
    interrupted earlier run left). Returns ``{"timings": {...}, "result": None}``."""
    import torch

    from geomprompt.training.warm_start import pretrain_encoder

    torch.set_num_threads(1)
    start = time.time()
    print(f"[demo] pretrain-encoder ({cfg.epochs} epochs on the training scenes' depth)")
    pretrain_encoder(cfg, force=True)
    return {"timings": {"pretrain-encoder": round(time.time() - start, 1)}, "result": None}


def _describe(kind: str, cfg: Any) -> tuple[str, str]:
    """What the log says a demo job does, and its timing key."""
    if kind == "train-segmenter" and cfg.init_checkpoint:
        what = (
            "RGB only" if cfg.depth_input == "zeros"
            else f"modality dropout {cfg.modality_dropout:g}"
        )  # fmt: skip
        text = f"train-segmenter ({cfg.epochs} epoch(s) from the frozen segmenter, {what})"
        return text, f"train-{Path(cfg.out).name}"
    if kind == "train-segmenter":
        return f"train-segmenter ({cfg.epochs} epochs, GT depth)", "train-segmenter"
    if kind == "alternatives":
        return "alternatives (clean, missing and degraded depth)", "alternatives"
    if kind == "train":
        return f"train --method {cfg.method} ({cfg.epochs} epochs)", f"train-{cfg.method}"
    if kind == "eval":
        return f"eval --depth-source {cfg.depth_source}", f"eval-{cfg.depth_source}"
    if kind == "sweep":
        return f"sweep {', '.join(cfg.corruptions)}", f"sweep-{'+'.join(cfg.corruptions)}"
    raise ValueError(f"unknown demo job kind {kind!r}")


def run_job(kind: str, cfg: Any) -> dict[str, Any]:
    """Run one command's config in this process on one thread: ``train-segmenter``, ``train``,
    ``eval``, ``sweep`` or ``alternatives`` (a training overwrites what an interrupted earlier
    run left). Returns ``{"timings": {...}, "result": ...}`` (the result of an evaluation or of
    the alternatives table, else ``None``)."""
    import torch

    from geomprompt.reproduce.runner import run_command

    torch.set_num_threads(1)  # one core per job: small ops scale badly across threads
    os.environ.setdefault("TQDM_MININTERVAL", "5")
    start = time.time()
    name = cfg.segmenter
    text, key = _describe(kind, cfg)
    print(f"[demo] {name}: {text}", flush=True)
    result = run_command(kind, cfg, state="restart")
    result = result if kind in ("eval", "alternatives") else None
    return {"timings": {f"{name}/{key}": round(time.time() - start, 1)}, "result": result}


def _sweep(cfg: Any) -> list[dict[str, Any]]:
    """``geomprompt sweep`` with ``cfg``; cells are cached in its folder, so a run over every
    corruption after the per-corruption jobs only reads them."""
    from geomprompt.evaluation.cli import run_sweep_config

    print(f"[demo] {cfg.segmenter}: sweep {', '.join(cfg.corruptions)}", flush=True)
    return run_sweep_config(cfg)


def _summary(name: str, evaluated: list[dict], cells: list[dict]) -> dict[str, Any]:
    """One segmenter's entry of ``results.json``: the clean sources and the sweep rows."""
    from geomprompt.reports.tables import robustness_rows

    keep = ("miou", "pixel_accuracy", "miou_present")
    return {
        "depth_sources": {r["depth_source"]: {k: r[k] for k in keep} for r in evaluated},
        "robustness": robustness_rows(cells, name),
    }

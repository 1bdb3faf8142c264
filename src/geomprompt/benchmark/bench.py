"""``run_bench``: GeomPrompt against the depth estimators it replaces, in one run on one device.

Reproduces the efficiency comparison of "GeomPrompt" (paper, section 4.5.1, Table 3;
authors' code kja7/geomprompt, MIT licence) and extends it: GeomPrompt, GeomPrompt-Recovery,
Depth Anything V2 ViT-S/ViT-B (``transformers``), Metric3Dv2 ViT-S (its ONNX file, when given),
and the frozen segmenters DFormer-Base and GeminiFusion MiT-B3, each at its own input size for
the same camera frame (:mod:`~geomprompt.benchmark.rows`).

The stages of a run, one function each: build the rows (:func:`build_rows`), count their
parameters, multiply-adds and memory (:func:`count_rows`), build and compare the prompt's fast
paths (:func:`try_fast_paths`), time everything round-robin (:func:`time_rows`), the whole frame
(:func:`whole_frame`), the depth health check (:func:`health_check`), then the report
(:func:`assemble_report`). Latency is batch 1 after warm-up, timed round-robin over all models
(robust ratios on a shared machine), with CUDA events and synchronisation on GPU.
"""

from __future__ import annotations

import copy
import platform
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import nn

from geomprompt.benchmark.config import BenchConfig
from geomprompt.benchmark.fast import PromptFn, cpu_bf16_support, list_fast_paths
from geomprompt.benchmark.rows import (
    DEFAULT_SPECS,
    LABELS,
    SEGMENTER_ROWS,
    Entry,
    build_entry,
    build_segmenter,
    input_sizes,
)
from geomprompt.extras import BACKEND_PACKAGES, missing_of

__all__ = ["BenchRun", "run_bench"]

Say = Callable[[str], None]


@dataclass
class BenchRun:
    """What one bench run has resolved and built, stage by stage.

    Attributes:
        cfg: the command's config.
        device: where the PyTorch rows run.
        precision: the resolved precision (``fp32``, ``bf16`` or ``fp16``) of every PyTorch row.
        specs: what each row key builds (:data:`~geomprompt.benchmark.rows.DEFAULT_SPECS` with
            the run's overrides).
        sizes: each row's input size ``(h, w)`` for the camera frame.
        checkpoints: the given weights per row key.
        entries: the built rows.
        skipped: rows that could not be built, with the reason.
        models: the report's per-row records.
        fast_paths: the prompt paths to try (``--fast-paths``, else those of the device whose
            packages are installed).
        fast_fns / fast_report: the prompt's fast paths (None: failed to build) and their infos.
    """

    cfg: BenchConfig
    device: torch.device
    precision: str
    specs: dict[str, dict[str, Any]]
    sizes: dict[str, tuple[int, int]]
    checkpoints: dict[str, str]
    entries: dict[str, Entry] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    models: dict[str, dict[str, Any]] = field(default_factory=dict)
    fast_paths: list[str] = field(default_factory=list)
    fast_fns: dict[str, PromptFn | None] = field(default_factory=dict)
    fast_report: dict[str, dict[str, Any]] = field(default_factory=dict)
    agreement_segmenter: str | None = None
    judge: dict[str, Any] | None = None

    @property
    def wants_fast_paths(self) -> bool:
        return "geomprompt_fastest" in self.cfg.models

    def autocast(self):
        from geomprompt import runtime

        return runtime.autocast(self.device, self.precision)


def run_bench(
    cfg: BenchConfig,
    overrides: dict[str, dict[str, Any]] | None = None,
    progress: Say | None = None,
) -> dict[str, Any]:
    """Benchmark the rows of ``cfg.models`` on one device (see the module docstring).

    Args:
        cfg: the command's config (checked here; see :class:`BenchConfig` for every setting).
        overrides: per-key changes merged into :data:`DEFAULT_SPECS` (tiny models in tests).
        progress: called with short status lines.

    Returns:
        The JSON-ready report (``device``, ``models``, ``fast_paths``, ``frame``,
        ``health_check``, ``ratios``, ``summary``, ``markdown``, ...).
    """
    from geomprompt.config import check_config

    check_config(cfg)
    say = progress or (lambda _msg: None)
    run = start_run(cfg, overrides)
    build_rows(run, say)
    count_rows(run, say)
    if run.wants_fast_paths:
        try_fast_paths(run, say)
    fastest = time_rows(run, say)
    frame = whole_frame(run, fastest, say) if fastest is not None else None
    return assemble_report(run, frame, health_check(run, say))


#: The optional packages each graph fast path runs on (the ``[deploy]`` extra).
_FAST_PATH_PACKAGES = {
    "onnxruntime": BACKEND_PACKAGES["onnxruntime"],
    "openvino_fp32": BACKEND_PACKAGES["openvino"],
    "openvino_bf16": BACKEND_PACKAGES["openvino"],
    "openvino_int8": (*BACKEND_PACKAGES["openvino"], "nncf"),
}


#: The optional packages of the rows that need one (Depth Anything V2: ``[baselines]``;
#: Metric3Dv2's ONNX release: ``[deploy]``); without them the row is skipped, the rest measured.
_ROW_PACKAGES = {
    "da2_vits": ("transformers",),
    "da2_vitb": ("transformers",),
    "da2_vitb_plain_attn": ("transformers",),
    "metric3d_vits": ("onnxruntime",),
}
#: The whole-frame table runs the segmenters and Depth Anything V2 in OpenVINO (fp32, INT8).
_FRAME_PACKAGES = (*BACKEND_PACKAGES["openvino"], "nncf")


def require_fast_path_packages(paths: list[str]) -> None:
    """Before any work: the packages of every fast path named in ``paths``, or the one-line
    error that names the extra to install."""
    from geomprompt.extras import require

    for path in paths:
        for package in _FAST_PATH_PACKAGES.get(path, ()):
            require(package, f"bench --fast-paths {path}")


def start_run(cfg: BenchConfig, overrides: dict[str, dict[str, Any]] | None) -> BenchRun:
    """Resolve the device and precision (once, here), the specs and each row's input size; seed
    torch with ``cfg.seed``."""
    from geomprompt import runtime
    from geomprompt.utils import parse_hw

    require_fast_path_packages(cfg.fast_paths)
    device = runtime.resolve_device(cfg.device)
    precision = runtime.resolve_precision(cfg.precision, device)
    specs = copy.deepcopy(DEFAULT_SPECS)
    for key, change in (overrides or {}).items():
        specs[key] = {**specs[key], **change}
    sizes = input_sizes(
        *parse_hw(cfg.size),
        da2_side=specs["da2_vits"]["input_side"],
        canvas=tuple(specs["metric3d_vits"]["canvas"]),
        gf_short_side=specs["geminifusion_mit_b3"]["short_side"],
    )
    torch.manual_seed(cfg.seed)
    return BenchRun(cfg, device, precision, specs, sizes, cfg.checkpoints())


def build_rows(run: BenchRun, say: Say) -> None:
    """Build every row of the run (GeomPrompt first when the fast paths need it), drawing the
    random inputs from one generator seeded with ``cfg.seed``, in row order."""
    gen = torch.Generator().manual_seed(run.cfg.seed)
    wanted = list(dict.fromkeys(run.cfg.models))
    if run.wants_fast_paths and "geomprompt" not in wanted:
        wanted.insert(0, "geomprompt")
    for key in wanted:  # the rows whose extra is missing, said before anything is built
        missing = missing_of(_ROW_PACKAGES.get(key, ()), f"the bench row {key}")
        if missing is not None:
            say(f"skipping {key}: {missing}")
            run.skipped[key] = missing
    if run.wants_fast_paths:
        cfg = run.cfg
        run.fast_paths = list(cfg.fast_paths) or _installed_paths(
            list_fast_paths(run.device.type, compile=cfg.compile), say
        )
    for key in wanted:
        if key == "geomprompt_fastest" or key in run.skipped:
            continue
        h, w = run.sizes[key]
        say(f"building {key} at {h}x{w}")
        entry = build_entry(
            key, run.specs[key], (h, w), run.checkpoints.get(key), run.device, gen,
            run.cfg.metric3d_onnx,
        )  # fmt: skip
        if isinstance(entry, str):
            run.skipped[key] = entry
        else:
            run.entries[key] = entry


def count_rows(run: BenchRun, say: Say) -> None:
    """Parameters, multiply-adds (fvcore rules, with and without attention) and peak memory of
    each row, into ``run.models``."""
    from geomprompt.benchmark.flops import count_ops, peak_memory

    for key, e in run.entries.items():
        say(f"counting {key}")
        info: dict[str, Any] = {
            "label": LABELS[key],
            "input_hw": list(run.sizes[key]),
            "weights": e.weights,
        }
        if e.module is not None:
            info["params_m"] = sum(p.numel() for p in e.module.parameters()) / 1e6
            try:
                info.update(count_ops(e.fn, *e.inputs).summary())
            except Exception as err:  # a model the fake-tensor pass cannot follow
                info["flops_error"] = f"{type(err).__name__}: {str(err)[:200]}"
            with run.autocast():
                info.update(peak_memory(e.fn, *e.inputs, module=e.module))
        else:
            info.update(e.counted or {})
        run.models[key] = info


def try_fast_paths(run: BenchRun, say: Say) -> None:
    """Build every fast path of GeomPrompt's prompt and compare it with eager fp32 through the
    frozen segmenters (and, with ``cfg.judge``, the trained judge), untimed."""
    from geomprompt.benchmark.compare import evaluate_fast_paths

    cfg = run.cfg
    names = run.fast_paths
    segs = _agreement_segmenters(run)
    run.agreement_segmenter = ", ".join(segs)
    gp = run.entries["geomprompt"]
    for name, (fn, info) in evaluate_fast_paths(gp.module, gp.inputs[0], names, segs, say).items():
        run.fast_fns[name], run.fast_report[name] = fn, info
    if cfg.judge:
        from geomprompt.benchmark.judge import apply_judge

        built = [n for n, fn in run.fast_fns.items() if fn is not None]
        run.judge = apply_judge(
            cfg.judge, run.fast_report, built, cfg.calibration_frames, cfg.seed, say
        )


def _installed_paths(names: list[str], say: Say) -> list[str]:
    """The default fast paths whose packages are installed; one line per path skipped."""
    kept = []
    for name in names:
        missing = missing_of(_FAST_PATH_PACKAGES.get(name, ()), f"the fast path {name}")
        if missing is None:
            kept.append(name)
        else:
            say(f"skipping the fast path {name}: {missing}")
    return kept


def _agreement_segmenters(run: BenchRun) -> dict[str, nn.Module]:
    """The frozen segmenters that judge the fast paths' segmentation agreement: those in this
    run (DFormer-Base, GeminiFusion MiT-B3 or their ``overrides``), else DFormer-Base alone."""
    from geomprompt.models.segmenter import FrozenSegmenter

    keys = [k for k in SEGMENTER_ROWS if k in run.entries]
    if keys:
        return {k: FrozenSegmenter(run.entries[k].module).to(run.device) for k in keys}
    spec, ckpt = run.specs["dformer_base"], run.checkpoints.get("dformer_base")
    model, _ = build_segmenter(spec, ckpt, run.device)
    return {"dformer_base": FrozenSegmenter(model).to(run.device)}


def time_rows(run: BenchRun, say: Say) -> dict[str, Any] | None:
    """Time every row and every built fast path round-robin; record the latencies and the
    ``geomprompt_fastest`` row. Returns that row's record (None without fast paths)."""
    from geomprompt.benchmark.compare import finish_fast_paths
    from geomprompt.benchmark.timing import latency_stats, time_interleaved

    cfg = run.cfg
    timed: dict[str, Callable[[], Any]] = {}
    for key, e in run.entries.items():
        timed[key] = (lambda e=e: _under(run.autocast, e.call)) if e.module is not None else e.call
    x = run.entries["geomprompt"].inputs[0] if run.fast_fns else None
    for name, fn in run.fast_fns.items():
        if fn is not None:
            timed[f"fast:{name}"] = lambda fn=fn: fn(x)
    say(f"timing {len(timed)} callables, {cfg.runs} rounds")
    times = time_interleaved(timed, cfg.runs, cfg.warmup, run.device, progress=say)
    for key in run.entries:
        run.models[key]["latency_ms"] = latency_stats(times[key])
    fastest = finish_fast_paths(run.fast_report, times) if run.fast_report else None
    if fastest is not None:
        gp = run.models["geomprompt"]
        run.models["geomprompt_fastest"] = {
            "label": f"GeomPrompt, fastest path ({fastest['path']})",
            **{k: gp[k] for k in ("input_hw", "weights", "params_m") if k in gp},
            **fastest,
            **({"judge": run.fast_report[fastest["path"]]["judge"]} if cfg.judge else {}),
        }
    return fastest


def _under(ctx: Callable[[], Any], fn: Callable[[], Any]) -> Any:
    with ctx():
        return fn()


def whole_frame(run: BenchRun, fastest: dict[str, Any], say: Say) -> dict[str, Any] | None:
    """The whole-frame table (:mod:`~geomprompt.benchmark.frame`) on a CPU with segmenter rows
    and thread counts, with a summary per segmenter; None when it does not apply."""
    from geomprompt.benchmark.frame import frame_summary, run_frame_bench

    segs = {k: run.entries[k].module for k in SEGMENTER_ROWS if k in run.entries}
    counts = sorted(set(run.cfg.frame_thread_counts()))
    if not segs or run.device.type != "cpu" or not counts:
        return None
    missing = missing_of(_FRAME_PACKAGES, "the whole-frame table")
    if missing is not None:
        say(f"skipping the whole-frame table: {missing}")
        return None
    prompt_paths = {"eager_fp32": run.fast_fns["eager_fp32"]}
    prompt_paths[fastest["path"]] = run.fast_fns[fastest["path"]]
    da2 = run.entries.get("da2_vitb")
    macs = {
        k: m["macs_with_attention_g"] for k, m in run.models.items() if "macs_with_attention_g" in m
    }
    frame = run_frame_bench(
        prompt_paths,
        run.entries["geomprompt"].inputs[0],
        segs,
        (da2.module, da2.inputs[0]) if da2 is not None else None,
        counts,
        run.cfg.frame_runs,
        run.cfg.warmup,
        macs,
        run.cfg.seed,
        say,
    )
    frame["summary"] = {key: frame_summary(frame, key) for key in segs}
    return frame


def health_check(run: BenchRun, say: Say) -> dict[str, Any] | None:
    """The per-frame depth health check of routing timed against the GeomPrompt row (None
    without that row)."""
    if "geomprompt" not in run.entries:
        return None
    from geomprompt.evaluation.routed.latency import health_latency

    say("timing the depth health check against GeomPrompt")
    return health_latency(
        run.sizes["geomprompt"],
        prompt=run.entries["geomprompt"].module,
        router=run.cfg.router,
        runs=run.cfg.runs,
        warmup=run.cfg.warmup,
        device=run.device,
    )


def assemble_report(
    run: BenchRun, frame: dict[str, Any] | None, health: dict[str, Any] | None
) -> dict[str, Any]:
    """The JSON-ready report: every measurement, the ratios between rows, the summary of what
    they mean and the Markdown tables."""
    from geomprompt.benchmark.report import markdown_table, ratios, summary
    from geomprompt.utils import parse_hw

    cfg = run.cfg
    report: dict[str, Any] = {
        "device": _describe(run.device),
        "device_type": run.device.type,
        "torch": torch.__version__,
        "frame_hw": list(parse_hw(cfg.size)),
        "threads": torch.get_num_threads(),
        "precision": run.precision,
        "runs": cfg.runs,
        "warmup": cfg.warmup,
        "weights_note": "random weights unless a checkpoint is named: latency, MACs and memory "
        "do not depend on the weight values; prompt differences and segmentation agreement do",
        "models": run.models,
        "fast_paths": run.fast_report,
        "agreement_segmenter": run.agreement_segmenter,
        "judge": run.judge if run.fast_report else None,
        "frame": frame,
        "skipped": run.skipped,
        "health_check": health,
    }
    report["ratios"] = ratios(run.models)
    for key, s in ((frame or {}).get("summary") or {}).items():
        if "da2_over_geomprompt" in s:
            report["ratios"][f"e2e_da2_vitb_over_geomprompt_{key}"] = s["da2_over_geomprompt"]
    report["summary"] = summary(report)
    report["markdown"] = markdown_table(report)
    return report


def _describe(dev: torch.device) -> str:
    if dev.type == "cuda":
        return f"cuda: {torch.cuda.get_device_name(dev)}"
    flags = cpu_bf16_support()
    names = ",".join(k for k, v in flags.items() if v) or "no bf16 flags"
    cpu = platform.processor() or platform.machine()
    return f"cpu: {cpu}, {torch.get_num_threads()} threads ({names})"

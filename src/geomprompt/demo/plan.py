"""The demo's plan: the paper's experiment plan (:mod:`geomprompt.reproduce`) at demo scale.

The runs are those of ``geomprompt reproduce`` (the experiment files ``main``, ``controls``,
``recovery`` and ``alternatives``), built by :func:`geomprompt.reproduce.build_plan` for two small segmenters the demo
trains first, with the sizes and schedules of a :class:`DemoPlan` as ``overrides``. The runs that
need downloaded weights (the depth estimators) stay out. Every run is the config of the command
that does it, so the commands in ``report.md`` are the configs' flags
(:func:`geomprompt.config.to_flags`).
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geomprompt.baselines.sources import source_names
from geomprompt.config import to_flags

__all__ = [
    "DEPTH_SOURCES",
    "ENCODER",
    "EXPERIMENTS",
    "FULL",
    "QUICK",
    "SEGMENTERS",
    "SEQUENCES_FOLDER",
    "SEGMENTER_OPTIONS",
    "ALTERNATIVES_SEVERITY",
    "SWEEP_CORRUPTIONS",
    "SWEEP_SEVERITIES",
    "DemoPlan",
    "DemoRuns",
    "WARM_START_FILE",
    "build_demo_plan",
    "check_segmenters",
    "command",
    "overrides",
    "segmenter_config",
]

#: The experiments the demo runs (the ablations are left to ``geomprompt reproduce``).
EXPERIMENTS = ("main", "controls", "recovery", "alternatives")
#: What the demo evaluates: every depth source that needs no downloaded weights (the references,
#: GeomPrompt and the handcrafted controls).
DEPTH_SOURCES: tuple[str, ...] = (
    *source_names("reference"),
    "geomprompt",
    *source_names("control"),
)
SWEEP_CORRUPTIONS = ("quantize", "dropout", "noise")
SWEEP_SEVERITIES = (0.1, 0.5, 0.9)
#: The severity of the degraded-depth conditions in the alternatives table.
ALTERNATIVES_SEVERITY = 0.5
#: Where the demo writes the sequences of the last-good-depth hold (``synth --sequences``).
SEQUENCES_FOLDER = "sequences"
ENCODER = "vit_tiny_patch16_224"
#: Where the demo writes its warm-start encoder (``DemoPlan.warm_start_epochs > 0``).
WARM_START_FILE = "runs/warm_start/encoder.safetensors"


@dataclass(frozen=True)
class DemoPlan:
    """Sizes and schedules of one demo run."""

    n_train: int
    n_test: int
    size: tuple[int, int]
    seg_epochs: int
    prompt_epochs: int
    recovery_epochs: int
    batch_size: int = 8
    seg_batch_size: int = 4
    seg_lr: float = 2e-3
    lr_encoder: float = 5e-4
    lr_decoder: float = 2e-3
    #: Recovery starts as the identity and has only ``recovery_epochs`` to learn its bounded
    #: correction: at 3x GeomPrompt's rates its 2 epochs match 4 epochs at 1x (DFormer-Tiny,
    #: seed 1: clean depth 52.4 -> 54.1, dropout 0.9 30.4 -> 41.0, quantize 0.9 49.7 -> 50.9
    #: mIoU). GeomPrompt itself keeps the lower rates: at 3x it fell from 22.3 to 15.2.
    #: What Recovery costs on clean depth still falls with epochs (5-epoch DFormer-Tiny, seed 1,
    #: GT 53.7: 2 / 3 / 4 epochs give 47.5 / 50.9 / 51.1 on clean depth and 47.3 / 50.5 / 51.2
    #: at quantize 0.9, where the broken depth gives 49.2), hence 3 in the full plan.
    recovery_lr_encoder: float = 1.5e-3
    recovery_lr_decoder: float = 6e-3
    scale_start: float = 40.0
    scale_end: float = 80.0
    warmup_epochs: float = 0.3
    val_fraction: float = 0.05
    ema_rate: float = 0.05
    protocol: str = "single"
    precision: str = "bf16"
    #: Run the alternatives experiment (``False``: the paper's experiments only, a few minutes
    #: less). Epochs of its fine-tunings of each frozen segmenter from its weights (modality
    #: dropout, RGB-only).
    alternatives: bool = True
    alternative_epochs: int = 1
    #: Sequences for the last-good-depth hold (``synth --sequences``; a quarter are test).
    sequences: int = 8
    sequence_frames: int = 30
    #: Epochs of the warm start (``pretrain-encoder``): one ViT pretrained on the generated
    #: training scenes' depth, which every prompt module of the demo then starts from, in place
    #: of the ImageNet weights the paper starts from. 0 (the default): randomly initialised
    #: ViTs, as the demo's numbers were made; whether it helps is not yet measured.
    warm_start_epochs: int = 0


# Generating scenes is cheap, so the plans favour many images and few epochs (less
# over-fitting of the randomly initialised ViT than many epochs over few images).
FULL = DemoPlan(
    n_train=1000, n_test=100, size=(96, 128), seg_epochs=5, prompt_epochs=4, recovery_epochs=3
)
QUICK = DemoPlan(
    n_train=240, n_test=48, size=(96, 128), seg_epochs=5, prompt_epochs=3, recovery_epochs=2
)

#: The default frozen segmenters: one per fusion family of the paper, small enough for a CPU.
#: ``--segmenters`` takes any registered segmenters (``dformerv2_tiny`` adds the third family).
SEGMENTERS: tuple[str, ...] = ("dformer_tiny", "geminifusion_mit_b0")
#: Per-segmenter demo settings (a segmenter not listed uses the defaults).
#: ``prompt_input_scale``: GeomPrompt's ViT sees the RGB upsampled by this factor. GeminiFusion
#: needs finer prompts than DFormer (at 96x128 the /16 token grid is only 6x8): x2 lifts its
#: GeomPrompt from 14.2 to 17.6 mIoU at the same epochs, while DFormer's does not gain. Recovery
#: keeps x1: the degraded depth it corrects carries the fine detail.
#: ``decoder_channels``: the Ham head's width, DFormer-Tiny's 128 for both DFormer families.
#: ``depth_prior_weight``: DFormerv2's geometry prior starts weighted toward depth (10, official
#: 1): at 1 the from-scratch model ignores depth (full plan, seed 0: GT 31.7 vs zeros 31.6); at
#: 10 it relies on it (42.6 vs 15.7) and GeomPrompt recovers 46% of that gap (docs/segmenters.md).
#: ``recovery``: settings of GeminiFusion's Recovery, which reads all three depth channels
#: (DFormer the first only): no PromptAdapter after the bounded correction (a free per-pixel map
#: of the three channels: trained with it, Recovery gave 39 mIoU whatever depth it was fed,
#: against 55 for clean depth) and the keep term (``keep_weight``: the correction of the images
#: left clean is penalised, so that it learns to leave good depth alone; clean depth 54.4 against
#: 53.3 without it). docs/prompt_modules.md has the measurements.
SEGMENTER_OPTIONS: dict[str, dict[str, Any]] = {
    "dformer_tiny": {"decoder_channels": 128},
    "dformerv2_tiny": {"decoder_channels": 128, "depth_prior_weight": 10.0},
    "geminifusion_mit_b0": {
        "prompt_input_scale": 2,
        "recovery": {"use_adapter": False, "keep_weight": 20.0},
    },
}

#: Every demo job reads its images in its own process (``--workers 0``): the jobs themselves
#: are the parallelism (one per core), and the numbers were made that way.
_LOADER_WORKERS = 0
#: Training settings of the demo that are not the paper's recipe, for every training run.
_SCALES = [0.75, 1.0, 1.25]
_VAL_EVERY = 10**6  # validate once, at the end


def _short_side(plan: DemoPlan) -> int | None:
    """The GeminiFusion protocol's short side: the images' own, so nothing is resized."""
    return min(plan.size) if plan.protocol == "geminifusion" else None


def _common(plan: DemoPlan, seed: int, device: str) -> dict[str, Any]:
    """Settings shared by the segmenter and the prompt trainings."""
    h, w = plan.size
    return {
        "crop": f"{h}x{w}",
        "batch_size": plan.batch_size,
        "effective_batch": plan.batch_size,
        "seed": seed,
        "warmup_epochs": plan.warmup_epochs,
        "val_fraction": plan.val_fraction,
        "workers": _LOADER_WORKERS,
        "precision": plan.precision,
        "checkpoint_every": 0,
        "scales": list(_SCALES),
        "val_every": _VAL_EVERY,
        "device": device,
    }


def segmenter_config(
    name: str, plan: DemoPlan, data: str, out: str | Path, seed: int = 0, device: str = "auto"
):
    """The ``train-segmenter`` run of segmenter ``name`` (trained on GT depth, then frozen):
    the step before the paper's plan, whose segmenters are given."""
    from geomprompt.training.config import SegmenterTrainConfig

    options = SEGMENTER_OPTIONS.get(name, {})
    common = {
        **_common(plan, seed, device),
        "batch_size": plan.seg_batch_size,
        "effective_batch": plan.seg_batch_size,
    }
    return SegmenterTrainConfig(
        data=str(data),
        segmenter=name,
        out=str(Path(out) / "runs" / name / "segmenter"),
        epochs=plan.seg_epochs,
        lr=plan.seg_lr,
        decoder_channels=options.get("decoder_channels", 0),
        depth_prior_weight=options.get("depth_prior_weight", 1.0),
        **common,
    )


def warm_start_config(
    plan: DemoPlan, data: str, out: str | Path, seed: int = 0, device: str = "auto"
):
    """The ``pretrain-encoder`` run that every prompt module of the demo starts from."""
    from geomprompt.training.warm_start import WarmStartConfig

    h, w = plan.size
    return WarmStartConfig(
        data=str(data),
        out=str(Path(out) / WARM_START_FILE),
        encoder=ENCODER,
        image_size=max(plan.size),
        epochs=plan.warm_start_epochs,
        batch_size=plan.batch_size,
        crop=f"{h}x{w}",
        scales=list(_SCALES),
        seed=seed,
        device=device,
        workers=_LOADER_WORKERS,
    )


def overrides(
    plan: DemoPlan, seed: int = 0, device: str = "auto", segmenters: tuple[str, ...] = ()
) -> dict[str, Any]:
    """The demo's scale as :func:`~geomprompt.reproduce.build_plan` ``overrides`` (the layered
    form of an experiment file's ``settings``): what differs between GeomPrompt and Recovery
    (epochs, learning rates, input scale) is listed once per method."""
    size = max(plan.size)
    evaluation = {
        "protocol": plan.protocol,
        "short_side": _short_side(plan),
        "workers": _LOADER_WORKERS,
        "device": device,
    }
    per_segmenter: dict[str, Any] = {}
    for name in segmenters:
        options = SEGMENTER_OPTIONS.get(name, {})
        scale = int(options.get("prompt_input_scale", 1))
        if scale != 1:
            per_segmenter[name] = {"geomprompt": {"input_scale": scale, "image_size": size * scale}}
        if options.get("recovery"):
            per_segmenter.setdefault(name, {})["recovery"] = dict(options["recovery"])
    return {
        "train": {
            **_common(plan, seed, device),
            "encoder": ENCODER,
            "image_size": size,
            "input_scale": 1,
            "ema_rate": plan.ema_rate,
            "scale_start": plan.scale_start,
            "scale_end": plan.scale_end,
        },
        "geomprompt": {
            "epochs": plan.prompt_epochs,
            "lr_encoder": plan.lr_encoder,
            "lr_decoder": plan.lr_decoder,
        },
        "recovery": {
            "epochs": plan.recovery_epochs,
            "lr_encoder": plan.recovery_lr_encoder,
            "lr_decoder": plan.recovery_lr_decoder,
        },
        "eval": dict(evaluation),
        "sweep": {
            **evaluation,
            "corruptions": list(SWEEP_CORRUPTIONS),
            "severities": list(SWEEP_SEVERITIES),
            "references": [],
        },
        "train-segmenter": {
            **_common(plan, seed, device),
            "batch_size": plan.seg_batch_size,
            "effective_batch": plan.seg_batch_size,
            "epochs": plan.alternative_epochs,
            "lr": plan.seg_lr / 2,  # a fine-tuning from the frozen segmenter's weights
            "warmup_epochs": min(plan.warmup_epochs, plan.alternative_epochs),
        },
        "alternatives": {
            "protocol": plan.protocol,
            "device": device,
            "corruptions": list(SWEEP_CORRUPTIONS),
            "severity": ALTERNATIVES_SEVERITY,
            "progress": False,
            "workers": _LOADER_WORKERS,
        },
        "segmenters": per_segmenter,
    }


def command(kind: str, cfg: Any) -> str:
    """``geomprompt KIND FLAGS`` that rebuilds ``cfg`` (``train`` always names its method)."""
    always = ("method",) if kind == "train" else ()
    return shlex.join(["geomprompt", kind, *to_flags(cfg, always)])


@dataclass
class DemoRuns:
    """Everything the demo runs: per segmenter its ``train-segmenter`` config, then the runs of
    the paper's plan at demo scale (:class:`geomprompt.reproduce.Run`: train, eval, sweep)."""

    segmenters: dict[str, Any]
    runs: list[Any]
    plan: Any = None
    notes: list[str] = field(default_factory=list)
    #: The ``pretrain-encoder`` config every prompt training starts from, or ``None``.
    warm_start: Any = None

    def of(self, segmenter: str, kind: str | None = None) -> list[Any]:
        """The plan's runs on ``segmenter`` (of ``kind``), in plan order."""
        return [
            r
            for r in self.runs
            if r.config.segmenter == segmenter and (kind is None or r.kind == kind)
        ]

    def evaluated(self, segmenter: str) -> tuple[str, ...]:
        return tuple(r.config.depth_source for r in self.of(segmenter, "eval"))

    def commands(self, segmenter: str) -> list[str]:
        """The commands of one segmenter's pipeline: its training, then its runs (trainings,
        evaluations, the sweep)."""
        order = {"train": 0, "train-segmenter": 0, "eval": 1, "sweep": 2, "alternatives": 3}
        runs = sorted(self.of(segmenter), key=lambda r: order[r.kind])
        seg = command("train-segmenter", self.segmenters[segmenter])
        return [seg, *(command(r.kind, r.config) for r in runs)]


def _family_key(name: str) -> str:
    """What the experiment files call a segmenter's family (``dformer``, ``geminifusion``)."""
    return name.split("_", 1)[0]


def check_segmenters(names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """``names`` as a tuple, checked: registered frozen segmenters, each once, at least one.

    Raises:
        ValueError: naming the bad entry and the registered segmenters to choose from.
    """
    from geomprompt.models import list_models, model_family
    from geomprompt.models.segmenter import SEGMENTER_FAMILIES

    names = tuple(names)
    choices = [n for n in list_models() if model_family(n) in SEGMENTER_FAMILIES]
    if not names:
        raise ValueError(f"--segmenters is empty: name at least one of {', '.join(choices)}")
    for name in names:
        if name not in choices:
            raise ValueError(
                f"--segmenters: {name!r} is not a registered frozen segmenter; choose from "
                f"{', '.join(choices)} (the demo's CPU-sized ones: dformer_tiny, "
                "geminifusion_mit_b0, dformerv2_tiny)"
            )
    if len(set(names)) != len(names):
        raise ValueError(f"--segmenters names a segmenter twice: {','.join(names)}")
    return names


def build_demo_plan(
    plan: DemoPlan,
    out: str | Path,
    data: str | Path,
    seed: int = 0,
    device: str = "auto",
    segmenters: tuple[str, ...] = SEGMENTERS,
    sequences: bool = True,
) -> DemoRuns:
    """The demo's runs: the segmenters' trainings and the paper's plan at demo scale on them.

    ``sequences``: the alternatives table has the sequences of ``OUT/sequences`` (generated
    scenes only) for its last-good-depth hold.

    Raises:
        ValueError: the experiment files no longer evaluate exactly :data:`DEPTH_SOURCES` (the
            report's tables and ``results.json`` are made for those).
    """
    from geomprompt.reproduce import Segmenter, build_plan

    segmenters = check_segmenters(segmenters)
    out = Path(out)
    seg_cfgs = {n: segmenter_config(n, plan, str(data), out, seed, device) for n in segmenters}
    frozen = [Segmenter(_family_key(n), n, seg_cfgs[n].out) for n in segmenters]
    layered = overrides(plan, seed, device, segmenters)
    layered["alternatives"]["sequences"] = str(out / SEQUENCES_FOLDER) if sequences else None
    warm = warm_start_config(plan, str(data), out, seed, device) if plan.warm_start_epochs else None
    if warm is not None:
        layered["train"]["encoder_weights"] = warm.out
    for name in segmenters:  # the router the demo's routing step fits
        own = layered["segmenters"].setdefault(name, {})
        own["alternatives"] = {"router": str(out / "runs" / name / "router")}
    experiments = (
        EXPERIMENTS if plan.alternatives else tuple(e for e in EXPERIMENTS if e != "alternatives")
    )
    full = build_plan(
        out,
        data,
        frozen,
        experiments,
        overrides=layered,
        every_segmenter=True,
        train_split_size=None if (Path(data) / "train.txt").is_file() else plan.n_train,
        report=False,
    )
    runs = [r for r in full.runs if r.runnable]
    demo = DemoRuns(seg_cfgs, runs, full, list(full.notes), warm)
    for name in segmenters:
        if set(demo.evaluated(name)) != set(DEPTH_SOURCES):
            raise ValueError(
                f"the demo evaluates {', '.join(DEPTH_SOURCES)}, but the plan of {EXPERIMENTS} "
                f"has {', '.join(demo.evaluated(name))} for {name}"
            )
    return demo

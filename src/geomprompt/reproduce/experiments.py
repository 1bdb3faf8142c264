"""The paper's experiments as YAML files, and the plan built from them.

Each file in ``geomprompt/reproduce/experiments/`` is one experiment of the paper: a description,
the segmenters it runs on (keys: ``dformer``, ``geminifusion``, ``dformerv2``), the settings that differ from the
config dataclasses' defaults (which are the paper's recipe) and its runs::

    description: one line for `geomprompt reproduce --list`
    segmenters: [dformer]            # optional: every segmenter given
    settings:                        # optional, layered from general to specific
      train: {...}                   # every training run (PromptTrainConfig fields)
      geomprompt: {...}              # training runs with method geomprompt
      recovery: {...}                # training runs with method recovery
      train-segmenter: {...}         # segmenter fine-tunings (SegmenterTrainConfig fields)
      eval: {...}                    # EvalConfig fields
      sweep: {...}                   # SweepConfig fields
      segmenters: {geminifusion: {eval: {...}}}   # the same, for one segmenter
    runs:
      - train: geomprompt-frozen_vit # -> OUT/runs/<segmenter model>/geomprompt-frozen_vit/
        settings: {ablation: frozen_vit}
      - eval: geomprompt             # a depth source -> OUT/results/<model>/<name>.json
        name: geomprompt-frozen_vit  # (default: the source)
        prompt: geomprompt-frozen_vit   # the training run giving the prompt (default geomprompt)
      - sweep: robustness            # -> OUT/sweeps/<model>/robustness/
        recovery: recovery           # the training run giving Recovery (default recovery)
      - train-segmenter: segmenter-rgb_only   # -> OUT/runs/<model>/segmenter-rgb_only/,
        settings: {depth_input: zeros}        #    fine-tuned from the frozen segmenter
      - alternatives: alternatives   # -> OUT/alternatives/<model>/alternatives/
        rgb_only: segmenter-rgb_only # (also prompt, recovery, dropout: training runs it reads)

:func:`build_plan` turns experiments into a :class:`~geomprompt.reproduce.plan.Plan` for any
segmenters, checkpoints and settings: ``geomprompt reproduce`` passes the paper's (DFormer-Base and
GeminiFusion MiT-B3 with the official files); a demo passes small segmenters it trained and
``overrides`` in the same layered form (epochs, batch sizes, encoder, protocol, ...), which win
over the files' settings.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from geomprompt.reproduce.plan import (
    SUNRGBD_TRAIN_IMAGES,
    Plan,
    Run,
    count_split,
    optimizer_steps,
)

__all__ = [
    "BASELINES",
    "EXPERIMENTS",
    "EXTRA_SEGMENTERS",
    "PAPER_SEGMENTERS",
    "Experiment",
    "Segmenter",
    "build_plan",
    "load_experiment",
    "paper_segmenters",
    "shipped_experiments",
]

#: The paper's experiments, in its order: what ``reproduce`` plans by default. Beyond the paper,
#: ``alternatives`` is shipped too (``--experiments alternatives``).
EXPERIMENTS = ("main", "controls", "recovery", "ablations")
#: Settings sections of an experiment file (and of ``overrides``).
_SECTIONS = ("train", "geomprompt", "recovery", "train-segmenter", "eval", "sweep", "alternatives")
_RUN_KINDS = ("train", "train-segmenter", "eval", "sweep", "alternatives")
#: Keys of an ``alternatives`` run naming the training runs it reads (config field each fills).
_ALTERNATIVE_INPUTS = {
    "prompt": ("prompt_checkpoint", "geomprompt"),
    "recovery": ("recovery_checkpoint", "recovery"),
    "dropout": ("dropout_checkpoint", None),
    "rgb_only": ("rgb_only_checkpoint", None),
}
#: Depth sources that need downloaded weights: the ``reproduce`` flag and a placeholder path.
BASELINES: dict[str, tuple[str, str]] = {
    "da2": ("--depth-anything-model", "PATH/TO/Depth-Anything-V2-Base-hf"),
    "da2-metric-indoor": (
        "--depth-anything-metric-model",
        "PATH/TO/Depth-Anything-V2-Metric-Indoor-Base-hf",
    ),
    "metric3d": ("--metric3d-onnx", "PATH/TO/metric3d-vit-small.onnx"),
}


@dataclass(frozen=True)
class Segmenter:
    """A frozen segmenter of the plan.

    Attributes:
        key: what experiment files call it (``dformer``, ``geminifusion``).
        model: the registered model (``dformer_base``).
        checkpoint: its weights; ``None``: not given (runs on it are kept but need ``flag``).
        flag: the ``reproduce`` flag that gives the checkpoint.
        placeholder: the path printed when the checkpoint is not given.
    """

    key: str
    model: str
    checkpoint: str | None = None
    flag: str = "--segmenter-checkpoint"
    placeholder: str = "PATH/TO/CHECKPOINT"


#: The paper's segmenters (SUN RGB-D): key -> (model, official checkpoint key, flag).
PAPER_SEGMENTERS: dict[str, tuple[str, str, str]] = {
    "dformer": ("dformer_base", "dformer_base.sunrgbd", "--dformer-checkpoint"),
    "geminifusion": (
        "geminifusion_mit_b3",
        "geminifusion_mit_b3.sunrgbd",
        "--geminifusion-checkpoint",
    ),
}


#: Segmenters beyond the paper, planned only when their checkpoint is given (``reproduce
#: --dformerv2-checkpoint``): the experiment files that list their key run on them too.
EXTRA_SEGMENTERS: dict[str, tuple[str, str, str]] = {
    "dformerv2": ("dformerv2_base", "dformerv2_base.sunrgbd", "--dformerv2-checkpoint"),
}


def paper_segmenters(checkpoints: Mapping[str, str | None] | None = None) -> list[Segmenter]:
    """DFormer-Base and GeminiFusion MiT-B3 with the given official files (``key -> path``),
    then each of :data:`EXTRA_SEGMENTERS` whose file is given (DFormerv2-B)."""
    from geomprompt.models.official import OFFICIAL_CHECKPOINTS

    checkpoints = checkpoints or {}
    out = []
    for key, (model, official, flag) in {**PAPER_SEGMENTERS, **EXTRA_SEGMENTERS}.items():
        if key in EXTRA_SEGMENTERS and not checkpoints.get(key):
            continue
        filename = OFFICIAL_CHECKPOINTS[official].filename
        out.append(Segmenter(key, model, checkpoints.get(key), flag, f"PATH/TO/{filename}"))
    return out


# ------------------------------------------------------------------------- experiments
@dataclass
class Experiment:
    """One experiment file, read."""

    name: str
    description: str
    runs: list[dict[str, Any]]
    segmenters: tuple[str, ...] | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    path: str = ""


def shipped_experiments() -> list[str]:
    """Names of the experiment files shipped with the package, the paper's order first."""
    folder = resources.files("geomprompt.reproduce") / "experiments"
    names = sorted(p.name[: -len(".yaml")] for p in folder.iterdir() if p.name.endswith(".yaml"))
    return [n for n in EXPERIMENTS if n in names] + [n for n in names if n not in EXPERIMENTS]


def load_experiment(name: str | Path) -> Experiment:
    """A shipped experiment by name, or an experiment file by path."""
    text_name = str(name)
    if text_name.endswith((".yaml", ".yml")) or "/" in text_name:
        path = Path(text_name)
        if not path.is_file():
            raise FileNotFoundError(f"experiment file {path} does not exist")
        text, where, stem = path.read_text(), str(path), path.stem
    else:
        file = resources.files("geomprompt.reproduce") / "experiments" / f"{text_name}.yaml"
        if not file.is_file():
            known = ", ".join(shipped_experiments())
            raise ValueError(
                f"unknown experiment {text_name!r}; shipped: {known} (or a .yaml path)"
            )
        text, where, stem = file.read_text(), f"experiments/{text_name}.yaml", text_name
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as err:
        raise ValueError(f"{where} is not valid YAML: {err}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{where}: expected a mapping with description, settings and runs")
    unknown = sorted(set(data) - {"description", "segmenters", "settings", "runs"})
    if unknown:
        raise ValueError(f"{where}: unknown keys {unknown}")
    runs = data.get("runs") or []
    if not isinstance(runs, list) or not runs:
        raise ValueError(f"{where}: `runs` must be a non-empty list")
    for i, entry in enumerate(runs):
        kinds = [k for k in _RUN_KINDS if isinstance(entry, dict) and k in entry]
        if len(kinds) != 1:
            raise ValueError(f"{where}: runs[{i}] must have exactly one of {', '.join(_RUN_KINDS)}")
        extra = set(entry) - {kinds[0], "name", "settings", *_ALTERNATIVE_INPUTS}
        if extra:
            raise ValueError(f"{where}: runs[{i}]: unknown keys {sorted(extra)}")
    segs = data.get("segmenters")
    settings = data.get("settings") or {}
    _check_layer(settings, where, allow_segmenters=True)
    return Experiment(
        name=stem,
        description=str(data.get("description", "")).strip(),
        runs=runs,
        segmenters=tuple(segs) if segs else None,
        settings=settings,
        path=where,
    )


def _check_layer(layer: Any, where: str, allow_segmenters: bool) -> None:
    if not isinstance(layer, dict):
        raise ValueError(f"{where}: settings must be a mapping of {', '.join(_SECTIONS)}")
    allowed = set(_SECTIONS) | ({"segmenters"} if allow_segmenters else set())
    unknown = sorted(set(layer) - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown settings sections {unknown}; valid: {sorted(allowed)}")
    for section in _SECTIONS:
        if not isinstance(layer.get(section, {}), dict):
            raise ValueError(f"{where}: settings.{section} must be a mapping of config fields")
    for key, sub in (layer.get("segmenters") or {}).items():
        _check_layer(sub, f"{where}: segmenters.{key}", allow_segmenters=False)


# -------------------------------------------------------------------------------- plan
def _classes() -> dict[str, type]:
    from geomprompt.evaluation.alternatives import AlternativesConfig
    from geomprompt.evaluation.config import EvalConfig, SweepConfig
    from geomprompt.training.config import PromptTrainConfig, SegmenterTrainConfig

    return {
        "train": PromptTrainConfig,
        "train-segmenter": SegmenterTrainConfig,
        "eval": EvalConfig,
        "sweep": SweepConfig,
        "alternatives": AlternativesConfig,
    }


def _layers(layer: Mapping[str, Any], seg: Segmenter, sections: Sequence[str]) -> list[dict]:
    """The dicts of ``layer`` that apply to ``sections`` on ``seg``, general first."""
    out = [dict(layer.get(s) or {}) for s in sections]
    per = layer.get("segmenters") or {}
    for key in (seg.key, seg.model):
        out += [dict((per.get(key) or {}).get(s) or {}) for s in sections]
    return out


def _config(cls: type, values: dict[str, Any], where: str) -> Any:
    from geomprompt.config import config_from_mapping

    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ValueError(f"{where}: {cls.__name__} has no settings {unknown}")
    try:
        return config_from_mapping(_coerced(cls, values), cls)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {err}") from None


def _coerced(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """Values as their field's type where YAML leaves them otherwise: numbers PyYAML reads as
    strings (``3e-5``), whole numbers for floats, comma-separated strings for lists."""
    import types
    import typing

    def bare(tp: Any) -> Any:
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            return bare(next(a for a in typing.get_args(tp) if a is not type(None)))
        return tp

    def typed(tp: Any, value: Any) -> Any:
        tp = bare(tp)
        if isinstance(value, bool) or value is None:
            return value
        if tp is float and isinstance(value, (str, int)):
            return float(value)
        if tp is int and isinstance(value, str):
            return int(float(value))
        if typing.get_origin(tp) is list:
            item = (typing.get_args(tp) or (str,))[0]
            if isinstance(value, str):
                value = [v.strip() for v in value.split(",") if v.strip()]
            if isinstance(value, list):
                return [typed(item, v) for v in value]
        return value

    hints = typing.get_type_hints(cls)
    return {k: typed(hints[k], v) if k in hints else v for k, v in values.items()}


def build_plan(
    out: str | Path,
    data: str | Path | None,
    segmenters: Sequence[Segmenter] | None = None,
    experiments: Sequence[str | Path] = EXPERIMENTS,
    *,
    overrides: Mapping[str, Any] | None = None,
    baselines: Mapping[str, str | None] | None = None,
    nproc_per_node: int = 1,
    every_segmenter: bool = False,
    train_split_size: int | None = None,
    report: bool = True,
) -> Plan:
    """The runs of ``experiments`` on ``segmenters``, writing under ``out``.

    Args:
        out: the plan's output folder (``runs/``, ``results/``, ``sweeps/``, ``report/``).
        data: the dataset root; ``None`` prints a placeholder (the plan can still be printed).
        segmenters: the frozen segmenters (default: the paper's, without checkpoints).
        experiments: shipped experiment names or experiment file paths.
        overrides: settings in the experiment files' layered form (``train``, ``geomprompt``,
            ``recovery``, ``eval``, ``sweep``, ``segmenters``); they win over the files'.
        baselines: depth source -> its weights (``da2``, ``da2-metric-indoor``: a model folder;
            ``metric3d``: the ONNX file). A source without them is kept, marked as missing.
        nproc_per_node: processes per training run (for the printed command and the steps).
        every_segmenter: run every experiment on every segmenter given, also those the paper
            runs on one segmenter only (Recovery and the ablations: DFormer).
        train_split_size: images in the train split (default: counted in ``data/train.txt``,
            else SUN RGB-D's 5285).
        report: end with a ``report`` run over every result.
    """
    out = Path(out)
    segmenters = list(segmenters) if segmenters is not None else paper_segmenters()
    overrides = dict(overrides or {})
    _check_layer(overrides, "overrides", allow_segmenters=True)
    baselines = dict(baselines or {})
    notes: list[str] = []
    n_split = train_split_size
    if n_split is None:
        n_split = count_split(data)
        if n_split is None:
            n_split = SUNRGBD_TRAIN_IMAGES
            where = f"{data}/train.txt not found" if data is not None else "no --data"
            notes.append(f"Steps assume SUN RGB-D's {n_split} train images ({where}).")
        else:
            notes.append(f"Steps count the {n_split} images listed in {Path(data) / 'train.txt'}.")
    data_text = str(data) if data is not None else "PATH/TO/SUNRGBD"
    if nproc_per_node > 1:
        notes.append(f"Training runs on {nproc_per_node} processes (torchrun).")
    classes = _classes()
    runs: list[Run] = []
    by_name: dict[str, Run] = {}
    names, descriptions = [], {}
    for spec in experiments:
        exp = load_experiment(spec)
        names.append(exp.name)
        descriptions[exp.name] = exp.description
        for seg in segmenters:
            if exp.segmenters is not None and seg.key not in exp.segmenters and not every_segmenter:
                continue
            for i, entry in enumerate(exp.runs):
                run = _make_run(
                    exp, i, entry, seg, out, data_text, overrides, baselines, classes, by_name
                )
                if run.kind in ("train", "train-segmenter"):
                    run.steps = optimizer_steps(run.config, n_split, nproc_per_node)
                previous = by_name.get(run.name)
                if previous is not None:
                    if previous.config != run.config:
                        raise ValueError(
                            f"{run.name}: experiments {previous.experiment} and {exp.name} ask for "
                            "it with different settings"
                        )
                    continue
                by_name[run.name] = run
                runs.append(run)
    not_given = sorted({m for r in runs for m in r.missing})
    if not_given:
        notes.append(
            f"Not given: {', '.join(not_given)}: the runs that need them are commented out, with "
            "placeholder paths, and skipped when the plan runs."
        )
    if report and any(r.kind in ("eval", "sweep") for r in runs):
        folders = sorted({r.name.split("/")[0] for r in runs if r.kind in ("eval", "sweep")})
        from geomprompt.reports.cli import ReportConfig

        cfg = ReportConfig(results=[str(out / f) for f in folders], out=str(out / "report"))
        runs.append(Run("report", "report", out / "report", cfg, "report"))
        descriptions["report"] = "the paper's tables and figures from every result"
    return Plan(runs, out, names, descriptions, nproc_per_node, notes)


def _make_run(
    exp: Experiment,
    index: int,
    entry: dict[str, Any],
    seg: Segmenter,
    out: Path,
    data: str,
    overrides: Mapping[str, Any],
    baselines: Mapping[str, str | None],
    classes: dict[str, type],
    by_name: dict[str, Run],
) -> Run:
    kind = next(k for k in _RUN_KINDS if k in entry)
    where = f"{exp.path}: runs[{index}] ({kind} {entry[kind]}, {seg.model})"
    target = str(entry[kind])
    own = dict(entry.get("settings") or {})
    checkpoint = seg.checkpoint if seg.checkpoint is not None else seg.placeholder
    missing: list[str] = [] if seg.checkpoint is not None else [seg.flag]
    base = {"data": data, "segmenter": seg.model, "segmenter_checkpoint": checkpoint}
    needs: list[str] = []

    def upstream(train_name: str) -> str:
        name = f"runs/{seg.model}/{train_name}"
        if name not in by_name:
            raise ValueError(f"{where}: needs the training run {train_name!r}, defined before it")
        needs.append(name)
        missing.extend(m for m in by_name[name].missing if m not in missing)
        return str(by_name[name].path)

    if kind == "train":
        name = f"runs/{seg.model}/{target}"
        path = out / name
        method = own.get("method") or _merged(exp.settings, overrides, seg, ["train"]).get(
            "method", "geomprompt"
        )
        sections = ["train", method]
        values = {**base, **_merged(exp.settings, {}, seg, sections), **own}
        values.update(_merged({}, overrides, seg, sections))
        values["out"] = str(path)
        cfg = _config(classes["train"], values, where)
        row = (seg.model, cfg.ablation or cfg.method)
    elif kind == "eval":
        source = target
        name = f"results/{seg.model}/{entry.get('name', source)}.json"
        path = out / name
        values = {**base, **_merged(exp.settings, {}, seg, ["eval"]), **own}
        values.update(_merged({}, overrides, seg, ["eval"]))
        values.update(depth_source=source, out=str(path))
        row_what = source
        if source == "geomprompt":
            values["prompt_checkpoint"] = upstream(str(entry.get("prompt", "geomprompt")))
            ablation = by_name[needs[-1]].config.ablation
            row_what = ablation or source
        if source == "recovery":
            values["recovery_checkpoint"] = upstream(str(entry.get("recovery", "recovery")))
        if source in BASELINES:
            flag, placeholder = BASELINES[source]
            weights = baselines.get(source)
            if weights is None and values.get("depth_model") is None:
                missing.append(flag)
                values["depth_model"] = placeholder
            elif weights is not None:
                values["depth_model"] = str(weights)
        cfg = _config(classes["eval"], values, where)
        row = (seg.model, row_what)
    elif kind == "train-segmenter":
        name = f"runs/{seg.model}/{target}"
        path = out / name
        values = {"data": data, "segmenter": seg.model, "init_checkpoint": checkpoint}
        values.update({**_merged(exp.settings, {}, seg, [kind]), **own})
        values.update(_merged({}, overrides, seg, [kind]))
        values["out"] = str(path)
        cfg = _config(classes[kind], values, where)
        row = (seg.model, target)
    elif kind == "alternatives":
        name = f"alternatives/{seg.model}/{target}"
        path = out / name
        values = {**base, **_merged(exp.settings, {}, seg, [kind]), **own}
        values.update(_merged({}, overrides, seg, [kind]))
        for key, (field_name, default) in _ALTERNATIVE_INPUTS.items():
            run_name = entry.get(key, default)
            if run_name is not None:
                values[field_name] = upstream(str(run_name))
        values["out"] = str(path)
        cfg = _config(classes[kind], values, where)
        row = (seg.model, "alternatives")
    else:
        name = f"sweeps/{seg.model}/{target}"
        path = out / name
        values = {**base, **_merged(exp.settings, {}, seg, ["sweep"]), **own}
        values.update(_merged({}, overrides, seg, ["sweep"]))
        values["recovery_checkpoint"] = upstream(str(entry.get("recovery", "recovery")))
        values["out"] = str(path)
        cfg = _config(classes["sweep"], values, where)
        row = (seg.model, "sweep")
    return Run(
        kind,
        name,
        path,
        cfg,
        exp.name,
        segmenter=seg.key,
        needs=tuple(needs),
        missing=tuple(missing),
        row=row,
    )


def _merged(
    settings: Mapping[str, Any], overrides: Mapping[str, Any], seg: Segmenter, sections: list[str]
) -> dict[str, Any]:
    values: dict[str, Any] = {}
    for layer in (*_layers(settings, seg, sections), *_layers(overrides, seg, sections)):
        values.update(layer)
    return values

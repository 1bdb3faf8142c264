"""Robustness sweep: corruptions x severities, degraded depth vs GeomPrompt-Recovery.

Reproduces the protocol behind the robustness figure and the Recovery table of "GeomPrompt"
(section 4.4, Fig. 3 and Table 2; authors' code kja7/geomprompt, MIT): for each corruption and
severity (default 0.1..0.9), evaluate the frozen segmenter on the corrupted depth (``broken``)
and on the Recovery prompt computed from it (``recovery``).

Each cell is written to ``<out>/cells/<source>__<corruption>__<severity>.json`` as soon as it is
done (atomically: a sweep killed at any moment leaves whole cells only), with the settings it
was made with (``sweep_settings``: data, split, protocol, seed, precision, image count, and
digests of the segmenter's and Recovery's weights). A rerun into the same folder reuses every
cell whose settings are the current ones, says how many it reuses and computes the others, so
an interrupted sweep resumes where it stopped and ends with what an uninterrupted one writes;
cells made with other settings are computed again, with a warning naming what differs. At the
end ``sweep.json`` and ``sweep.csv`` are written; the ``sweep`` command then draws
``robustness.png`` with :mod:`geomprompt.reports.figures`.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from geomprompt import runtime
from geomprompt.evaluation.config import DEFAULT_SEVERITIES
from geomprompt.evaluation.evaluate import evaluate, load_frozen_segmenter
from geomprompt.evaluation.protocols import default_protocol, make_protocol

__all__ = [
    "DEFAULT_SEVERITIES",
    "SWEEP_FIELDS",
    "run_sweep",
    "weights_digest",
    "write_sweep_csv",
]
#: Columns of ``sweep.csv``.
SWEEP_FIELDS = (
    "depth_source",
    "corruption",
    "severity",
    "miou",
    "miou_present",
    "pixel_accuracy",
    "mean_accuracy",
    "num_images",
    "segmenter",
    "protocol",
)


def _cell_path(out: Path, source: str, corruption: str | None, severity: float | None) -> Path:
    sev = "clean" if severity is None else f"{float(severity):.2f}"
    return out / "cells" / f"{source}__{corruption or 'none'}__{sev}.json"


def _state_digest(state: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(state.items()):
        t = tensor.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()[:16]


def weights_digest(weights: nn.Module | str | os.PathLike) -> str:
    """A short SHA-256 of a state dict (names, dtypes, shapes and bytes): the identity of the
    weights a cell was made with, wherever they were loaded from. ``weights``: a module, or
    one of our checkpoints (folder, weights file or run folder), read without building it."""
    if isinstance(weights, nn.Module):
        return _state_digest(weights.state_dict())
    from safetensors.torch import load_file

    from geomprompt.models.io import WEIGHTS_NAME, resolve_checkpoint_dir

    return _state_digest(load_file(str(resolve_checkpoint_dir(weights) / WEIGHTS_NAME)))


def _json(value: Any) -> Any:
    """``value`` as it reads back from JSON (tuples become lists, paths strings)."""
    return json.loads(json.dumps(value, default=str))


def _read_cell(path: Path) -> dict[str, Any] | None:
    """A finished cell, or ``None`` (not written yet; a damaged file counts as not written)."""
    if not path.is_file():
        return None
    try:
        cell = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError):
        return None
    return cell if isinstance(cell, dict) and "miou" in cell else None


def _differences(old: dict[str, Any] | None, new: dict[str, Any]) -> list[str]:
    """What differs between the settings a cell was made with and the current ones."""
    if old is None:
        return ["settings not recorded (an earlier version)"]
    keys = [k for k in new if old.get(k) != new[k]] + [k for k in old if k not in new]
    return [f"{k} {old.get(k)!r} -> {new.get(k)!r}" for k in keys]


def write_sweep_csv(path: str | os.PathLike, rows: Sequence[dict[str, Any]]) -> Path:
    """One line per cell with :data:`SWEEP_FIELDS`."""
    from geomprompt.utils import atomic_write

    def write(tmp: Path) -> None:
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(SWEEP_FIELDS), extrasaction="ignore")
            w.writeheader()
            for row in rows:
                w.writerow({k: row.get(k) for k in SWEEP_FIELDS})

    return atomic_write(path, write)


def run_sweep(
    data: Any,
    segmenter: str | nn.Module,
    segmenter_checkpoint: str | os.PathLike | None,
    recovery_checkpoint: str | os.PathLike | nn.Module | None,
    out: str | os.PathLike,
    corruptions: Sequence[str] | None = None,
    severities: Sequence[float] = DEFAULT_SEVERITIES,
    sources: Sequence[str] = ("broken", "recovery"),
    references: Sequence[str] = (),
    protocol: str | None = None,
    split: str = "test",
    max_images: int | None = None,
    device: str | torch.device = "auto",
    resume: bool = True,
    progress: bool = True,
    **eval_options: Any,
) -> list[dict[str, Any]]:
    """Run (or resume) a robustness sweep and write its outputs under ``out``.

    Args:
        data: dataset root or dataset object.
        segmenter, segmenter_checkpoint: the frozen segmenter (name + weights, or a module).
        recovery_checkpoint: the GeomPrompt-Recovery checkpoint (or module); needed when
            ``"recovery"`` is in ``sources``.
        out: output folder (``cells/``, ``sweep.json``, ``sweep.csv``).
        corruptions: names (default: all seven).
        severities: severities per corruption (default 0.1..0.9).
        sources: the corrupted-depth sources to compare (``broken``, ``recovery``).
        references: clean sources drawn as horizontal lines (e.g. ``gt``, ``zeros``).
        protocol, split, max_images, device: as :func:`evaluate`.
        resume: reuse the cells in ``out/cells`` made with the same settings (``False``
            recomputes every cell).
        progress: progress bars.
        **eval_options: more :func:`evaluate` keywords (``scales``, ``precision``, ``seed``, ...).

    Returns:
        The cell results (clean references first), as in ``sweep.json``.
    """
    from tqdm import tqdm

    from geomprompt.corruptions import list_corruptions
    from geomprompt.evaluation.depth_sources import build_depth_source
    from geomprompt.utils import write_json

    names = list(corruptions) if corruptions else list_corruptions()
    unknown = [c for c in names if c not in list_corruptions()]
    if unknown:
        raise ValueError(f"unknown corruption(s) {unknown}; choose from {list_corruptions()}")
    if "recovery" in sources and recovery_checkpoint is None:
        raise ValueError("the recovery source needs --recovery-checkpoint (a Recovery checkpoint)")
    out = Path(out)
    dev = runtime.resolve_device(device)
    seg = load_frozen_segmenter(segmenter, segmenter_checkpoint, dev)
    if isinstance(protocol, str) or protocol is None:
        proto = make_protocol(
            protocol or default_protocol(seg.family),
            eval_options.pop("scales", None),
            eval_options.pop("flip", None),
            eval_options.pop("short_side", None),
        )
    else:
        proto = protocol
    seed = int(eval_options.pop("seed", 0))
    settings: dict[str, Any] = {
        "data": os.path.abspath(data) if isinstance(data, str | os.PathLike) else repr(data),
        "split": split,
        "protocol": proto.name,
        "protocol_settings": proto.describe(),
        "seed": seed,
        "max_images": max_images,
        "segmenter": getattr(seg.model, "model_name", type(seg.model).__name__),
        "segmenter_weights": weights_digest(seg.model),
        "precision": eval_options.get("precision", "auto"),
    }
    settings = _json(settings)
    if "recovery" in sources:
        recovery_settings = {**settings, "recovery_weights": weights_digest(recovery_checkpoint)}
    recovery_module = None
    cells: list[tuple[str, str | None, float | None]] = [(r, None, None) for r in references]
    cells += [(s, c, float(v)) for c in names for v in severities for s in sources]
    # Which cells are done (same settings), which were made otherwise, which are new.
    done: dict[int, dict[str, Any]] = {}
    stale: list[list[str]] = []
    for i, (source_name, corruption, severity) in enumerate(cells):
        expect = recovery_settings if source_name == "recovery" else settings
        cell = _read_cell(_cell_path(out, source_name, corruption, severity)) if resume else None
        if cell is None:
            continue
        if cell.get("sweep_settings") == expect:
            done[i] = cell
        else:
            stale.append(_differences(cell.get("sweep_settings"), expect))
    main_process = runtime.is_main_process()
    if stale and main_process:
        from geomprompt import checks

        seen = sorted({d for diff in stale for d in diff})
        checks.warn(
            "sweep",
            f"{len(stale)} cell(s) in {out / 'cells'} were made with other settings "
            f"({'; '.join(seen[:4])}{'; ...' if len(seen) > 4 else ''}): computing them again "
            "(their files are replaced); use another --out to keep both",
        )
    if main_process:
        print(
            f"sweep: {len(cells)} cells: {len(done)} reused from {out / 'cells'} (made with the "
            f"same settings), {len(cells) - len(done)} to compute",
            flush=True,
        )
    results: list[dict[str, Any]] = []
    bar = tqdm(list(enumerate(cells)), desc="sweep", disable=not progress or not main_process)
    for i, (source_name, corruption, severity) in bar:
        bar.set_postfix_str(f"{source_name} {corruption or ''} {severity or ''}".strip())
        path = _cell_path(out, source_name, corruption, severity)
        cell = done.get(i)
        if cell is None:
            prompt = None
            if source_name == "recovery":
                if recovery_module is None:
                    from geomprompt.models.io import load_prompt

                    seg_name = getattr(seg.model, "model_name", None)
                    loaded = load_prompt(recovery_checkpoint, "recovery", seg_name)
                    recovery_module = loaded.module.to(dev)
                    recovery_info = loaded.info
                prompt = recovery_module
            source = build_depth_source(
                source_name,
                seg,
                recovery_checkpoint=prompt,
                corruption=corruption,
                severity=severity,
                device=dev,
                seed=seed,
            )
            if source_name == "recovery":
                source.info.update(recovery_info)
            cell = evaluate(
                data,
                seg,
                segmenter_checkpoint,
                source,
                protocol=proto,
                split=split,
                max_images=max_images,
                device=dev,
                seed=seed,
                progress=progress,
                **eval_options,
            )
            cell["max_images"] = max_images
            cell["sweep_settings"] = recovery_settings if source_name == "recovery" else settings
            if main_process:
                write_json(path, cell)
            runtime.barrier()
        results.append(cell)
    if runtime.is_main_process():
        summary = [{k: v for k, v in r.items() if k != "confusion_matrix"} for r in results]
        write_json(out / "sweep.json", summary)
        write_sweep_csv(out / "sweep.csv", summary)
    runtime.barrier()
    return results

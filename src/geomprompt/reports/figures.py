"""The paper's figures from result JSONs and saved examples (matplotlib, Agg backend).

Figures of "GeomPrompt" (CVPR 2026 workshop): the robustness curves (mIoU vs
severity, degraded depth vs GeomPrompt-Recovery, one panel per corruption), the training
ablation bars, and a qualitative grid (RGB, GT depth, prompt, predictions).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.baselines.sources import source_label

__all__ = [
    "ablation_figure",
    "label_colours",
    "load_examples",
    "qualitative_grid",
    "robustness_figure",
]

#: Curves: depth source -> (colour, marker); references: (colour, line style). The legend's
#: labels come from the depth-source registry (:mod:`geomprompt.baselines.sources`).
_SOURCE_STYLE = {"broken": ("tab:red", "o"), "recovery": ("tab:blue", "s")}
_REFERENCE_STYLE = {"gt": ("k", "--"), "zeros": ("0.5", ":")}


def _pyplot():
    from geomprompt.extras import require

    matplotlib = require("matplotlib", "drawing a figure")
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str | os.PathLike) -> Path:
    from geomprompt.utils import atomic_write

    path = Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    atomic_write(path, lambda tmp: fig.savefig(tmp, format=fmt, dpi=150, bbox_inches="tight"))
    _pyplot().close(fig)
    return path


def robustness_figure(
    results: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    segmenter: str | None = None,
    metric: str = "miou",
) -> Path:
    """mIoU vs severity, ``broken`` vs ``recovery``, one panel per corruption; clean ``gt`` /
    ``zeros`` results of the same segmenter become horizontal reference lines."""
    plt = _pyplot()
    segs = sorted({r["segmenter"] for r in results if r.get("corruption")})
    if not segs:
        raise ValueError("no corrupted-depth results to plot (run `geomprompt sweep` first)")
    seg = segmenter or segs[0]
    rows = [r for r in results if r.get("segmenter") == seg]
    corruptions = [c for c in _ordered({r["corruption"] for r in rows if r.get("corruption")})]
    n = len(corruptions)
    cols = min(n, 4)
    fig, axes = plt.subplots(
        (n + cols - 1) // cols,
        cols,
        figsize=(3.4 * cols, 2.8 * ((n + cols - 1) // cols)),
        squeeze=False,
        sharey=True,
    )
    for ax, corruption in zip(axes.flat, corruptions):
        for source, (colour, marker) in _SOURCE_STYLE.items():
            label = source_label(source)
            pts = sorted(
                (float(r["severity"]), float(r[metric]))
                for r in rows
                if r.get("corruption") == corruption and r.get("depth_source") == source
            )
            if pts:
                xs, ys = zip(*pts)
                ax.plot(xs, ys, marker=marker, color=colour, label=label, lw=1.5, ms=4)
        for source, (colour, style) in _REFERENCE_STYLE.items():
            label = source_label(source)
            ref = [r for r in rows if r.get("depth_source") == source and not r.get("corruption")]
            if ref:
                best = max(ref, key=lambda r: int(r.get("num_images", 0)))
                ax.axhline(float(best[metric]), color=colour, ls=style, lw=1, label=label)
        ax.set_title(corruption.replace("_", " "))
        ax.set_xlabel("severity")
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("mIoU (%)" if metric == "miou" else metric)
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), bbox_to_anchor=(0.5, -0.02))
    fig.suptitle(f"Degraded depth vs recovered prompt ({seg})")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    return _save(fig, path)


def _ordered(names: set[str]) -> list[str]:
    from geomprompt.reports.tables import CORRUPTION_NAMES

    order = list(CORRUPTION_NAMES)
    return sorted(names, key=lambda c: (order.index(c) if c in order else len(order), c))


def ablation_figure(
    results: Sequence[Mapping[str, Any]],
    path: str | os.PathLike,
    segmenter: str | None = None,
    metric: str = "miou",
) -> Path:
    """Bars of each GeomPrompt variant's mIoU, with the full model as a dashed line."""
    from geomprompt.reports.tables import _pick, _variant

    plt = _pyplot()
    clean = [
        r for r in results if r.get("depth_source") == "geomprompt" and not r.get("corruption")
    ]
    segs = sorted({r["segmenter"] for r in clean})
    if not segs:
        raise ValueError("no GeomPrompt results to plot ablations from")
    seg = segmenter or segs[0]
    variants = sorted(
        {_variant(r) for r in clean if r["segmenter"] == seg}, key=lambda v: (v != "full", v)
    )
    values = [float(_pick(clean, seg, "geomprompt", variant=v)[metric]) for v in variants]
    fig, ax = plt.subplots(figsize=(1.2 + 1.1 * len(variants), 3.2))
    colours = ["tab:blue" if v == "full" else "tab:gray" for v in variants]
    ax.bar(range(len(variants)), values, color=colours)
    if "full" in variants:
        base = values[variants.index("full")]
        ax.axhline(base, color="tab:blue", ls="--", lw=1)
        for i, v in enumerate(values):
            if variants[i] != "full":
                ax.text(i, v, f"{v - base:+.1f}", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(variants)), variants, rotation=30, ha="right")
    ax.set_ylabel("mIoU (%)")
    lo = min(values)
    ax.set_ylim(max(0.0, lo - 5.0), max(values) + 2.0)
    ax.set_title(f"Training ablations ({seg})")
    fig.tight_layout()
    return _save(fig, path)


def label_colours(num_classes: int) -> np.ndarray:
    """A fixed palette ``(num_classes + 1, 3)`` uint8; the last entry (ignore) is black."""
    rng = np.random.default_rng(7)
    palette = rng.integers(40, 256, (num_classes, 3)).astype(np.uint8)
    return np.concatenate([palette, np.zeros((1, 3), np.uint8)])


def _colour(label: np.ndarray, palette: np.ndarray) -> np.ndarray:
    idx = np.where(label == 255, len(palette) - 1, np.minimum(label, len(palette) - 2))
    return palette[idx]


def load_examples(path: str | os.PathLike) -> list[dict[str, np.ndarray]]:
    """Read the ``.npz`` written by :func:`geomprompt.evaluation.evaluate.save_examples`."""
    data = np.load(path, allow_pickle=False)
    out: dict[int, dict[str, np.ndarray]] = {}
    for key in data.files:
        i, field = key.split("_", 1)
        out.setdefault(int(i), {})[field] = data[key]
    return [out[i] for i in sorted(out)]


def qualitative_grid(
    examples: Mapping[str, Sequence[Mapping[str, Any]]],
    path: str | os.PathLike,
    prompt_source: str = "geomprompt",
    max_rows: int = 4,
    num_classes: int | None = None,
) -> Path:
    """One row per image: RGB, GT depth, the prompt (``prompt_source``'s depth view), GT labels
    and every source's prediction.

    Args:
        examples: depth source -> its examples (from ``evaluate(..., examples=N)`` or
            :func:`load_examples`); images are matched by ``index``.
        path: output image.
        prompt_source: whose depth view is shown as "prompt".
        max_rows: at most this many images.
        num_classes: palette size (default: the largest label / prediction + 1).
    """
    plt = _pyplot()
    if not examples:
        raise ValueError("no examples to draw (run `geomprompt eval --examples N` first)")
    by_source = {s: {int(e["index"]): e for e in ex} for s, ex in examples.items() if ex}
    first = next(iter(by_source.values()))
    indices = [i for i in first if all(i in ex for ex in by_source.values())][:max_rows]
    if not indices:
        raise ValueError("the sources' examples share no image index")
    if num_classes is None:
        top = max(
            int(np.max(np.where(e[k] == 255, 0, e[k])))
            for ex in by_source.values()
            for e in ex.values()
            for k in ("label", "prediction")
        )
        num_classes = top + 1
    palette = label_colours(num_classes)
    columns = ["RGB", "GT depth"]
    if prompt_source in by_source:
        columns.append("prompt")
    columns.append("GT labels")
    columns += [f"pred: {s}" for s in by_source]
    fig, axes = plt.subplots(
        len(indices),
        len(columns),
        figsize=(2.0 * len(columns), 1.7 * len(indices)),
        squeeze=False,
    )
    for r, i in enumerate(indices):
        e = first[i]
        panels = [(e["rgb"], None), (e["gt_depth"], "gray")]
        if prompt_source in by_source:
            panels.append((by_source[prompt_source][i]["depth_view"], "gray"))
        panels.append((_colour(e["label"], palette), None))
        panels += [(_colour(ex[i]["prediction"], palette), None) for ex in by_source.values()]
        for c, (img, cmap) in enumerate(panels):
            ax = axes[r, c]
            ax.imshow(img, cmap=cmap, vmin=0 if cmap else None, vmax=255 if cmap else None)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(columns[c], fontsize=8)
    fig.tight_layout()
    return _save(fig, path)

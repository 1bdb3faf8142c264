"""Tables and figures of the paper from evaluation results (``geomprompt report``)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["write_report"]


def write_report(
    results: Sequence[dict[str, Any]],
    out: str | os.PathLike,
    metric: str = "miou",
    high_severity: float = 0.9,
    segmenter: str | None = None,
    max_rows: int = 4,
    figures: bool = True,
) -> dict[str, Path]:
    """Write every table (``tables.md``, ``tables.tex``) and every figure the results allow
    (``robustness.png``, ``ablations.png``, ``qualitative.png``) into ``out``.

    Args:
        results: result dicts (see :func:`geomprompt.reports.tables.load_results`).
        out: output folder.
        metric: ``miou`` (all classes, DFormer) or ``miou_present`` (the authors' averaging).
        high_severity: severities at or above this count as "high" in the recovery table.
        segmenter: the segmenter drawn in the figures (default: the first, DFormer first).
        max_rows: images in the qualitative grid.
        figures: draw the figures (``False``: the tables only, e.g. without matplotlib).

    Returns:
        Name -> path of what was written.
    """
    from geomprompt.reports import figures, tables
    from geomprompt.utils import atomic_write

    if metric not in ("miou", "miou_present"):
        raise ValueError(f"--metric must be miou or miou_present, got {metric!r}")
    if not results:
        raise ValueError("no results to report (pass result JSONs or folders holding them)")
    out = Path(out)
    built = [
        tables.main_table(results, metric),
        tables.naive_table(results, metric),
        tables.recovery_table(results, high_severity, metric),
        tables.ablation_table(results, metric),
    ]
    built = [t for t in built if t.rows and any(c != "–" for r in t.rows for c in r[1:])]
    written: dict[str, Path] = {}
    md = "\n".join(t.to_markdown() for t in built)
    tex = "\n".join(t.to_latex() for t in built)
    written["tables.md"] = atomic_write(out / "tables.md", lambda p: p.write_text(md))
    written["tables.tex"] = atomic_write(out / "tables.tex", lambda p: p.write_text(tex))
    if not figures:
        return written
    if any(r.get("corruption") for r in results):
        written["robustness.png"] = figures.robustness_figure(
            results, out / "robustness.png", segmenter, metric
        )
    if any(r.get("depth_source") == "geomprompt" and not r.get("corruption") for r in results):
        written["ablations.png"] = figures.ablation_figure(
            results, out / "ablations.png", segmenter, metric
        )
    examples = _examples(results, segmenter)
    if examples:
        written["qualitative.png"] = figures.qualitative_grid(
            examples, out / "qualitative.png", max_rows=max_rows
        )
    return written


def _examples(results: Sequence[dict[str, Any]], segmenter: str | None) -> dict[str, list]:
    """Depth source -> saved examples of the clean results of one segmenter, for the sources of
    the main comparison (:data:`~geomprompt.reports.tables.MAIN_ROWS`, in its order; the
    handcrafted controls are left out of the grid)."""
    from geomprompt.reports.figures import load_examples
    from geomprompt.reports.tables import MAIN_ROWS

    order = [source for source, _ in MAIN_ROWS]
    with_files = [
        r
        for r in results
        if r.get("examples_file")
        and Path(r["examples_file"]).is_file()
        and not r.get("corruption")
        and r.get("depth_source") in order
    ]
    if not with_files:
        return {}
    segs = sorted(
        {r["segmenter"] for r in with_files}, key=lambda n: (not n.startswith("dformer"), n)
    )
    seg = segmenter if segmenter in segs else segs[0]
    out: dict[str, list] = {}
    with_files.sort(key=lambda r: order.index(r["depth_source"]))
    for r in with_files:
        if r["segmenter"] == seg and r["depth_source"] not in out:
            if (
                r["depth_source"] == "geomprompt"
                and (r.get("label") or r.get("prompt_variant", "full")) != "full"
            ):
                continue
            out[r["depth_source"]] = load_examples(r["examples_file"])
    return out

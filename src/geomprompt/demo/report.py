"""The demo's ``report.md`` and terminal summary.

Every table is one of :mod:`geomprompt.reports.tables` (the tables of ``geomprompt report``, with
its labels from the depth-source registry), built from the demo's result dicts; the figures are
those ``geomprompt report`` draws (:func:`geomprompt.reports.write_report`).
"""

from __future__ import annotations

import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from geomprompt.baselines.sources import source_label, source_names
from geomprompt.reports import tables

__all__ = ["HIGH_SEVERITY", "demo_tables", "summary_lines", "write_demo_report"]

#: "High severity" in the claims and Table 3: the demo's highest severity.
HIGH_SEVERITY = 0.9
#: Table 1's rows: the sources the demo evaluates outside the handcrafted controls.
_MAIN_SOURCES = ("gt", "zeros", "geomprompt")


def demo_tables(results: Sequence[dict[str, Any]]) -> list[tuple[str, tables.Table]]:
    """``(heading, table)`` of every table in the report, from the eval results and sweep cells."""
    return [
        (
            "Table 1: depth input vs mIoU / pixel accuracy (test split)",
            tables.main_table(results, sources=_MAIN_SOURCES),
        ),
        ("Table 2: handcrafted pseudo-depth controls (mIoU)", tables.naive_table(results)),
        (
            "Table 3: GeomPrompt-Recovery vs the degraded depth (mIoU)",
            tables.robustness_table(results),
        ),
        (
            "Table 3 as in the paper: mean gain and gain at high severity",
            tables.recovery_table(results, HIGH_SEVERITY),
        ),
        ("The paper's claims, measured", tables.claims_table(results, HIGH_SEVERITY)),
    ]


def write_demo_report(
    out: str | os.PathLike,
    results: dict[str, Any],
    all_results: Sequence[dict[str, Any]],
    device: str = "cpu",
    streams: Sequence[dict[str, Any]] | None = None,
    alternatives: Sequence[dict[str, Any]] | None = None,
    figures: bool = True,
) -> Path:
    """Write ``out/report.md`` and the figures (with ``tables.md`` / ``tables.tex``) under
    ``out/figures``.

    Args:
        out: the demo's folder.
        results: what ``results.json`` holds (data, seed, seconds, timings, commands).
        all_results: the result dicts of every evaluation and sweep cell.
        device: where the jobs ran, for the header.
        streams: ``stream-eval`` results (one per segmenter): their tables and
            ``figures/stream.png`` (per-frame route and mIoU) join the report.
        alternatives: ``geomprompt alternatives`` results (one per segmenter): their tables
            and summaries join the report.
        figures: draw the figures (``False``: without matplotlib, the report says so).
    """
    from geomprompt.reports import write_report
    from geomprompt.utils import atomic_write

    out = Path(out)
    drawn = write_report(list(all_results), out / "figures", figures=figures)
    parts = [
        "# geomprompt demo report",
        "",
        f"Data: `{results['data']}`; seed {results['seed']}; wall time {results['seconds']} s "
        f"on {_machine()} (device: {device}).",
        "The prompt modules use a randomly initialised ViT-Tiny/16 (no pretrained weights can "
        "be downloaded here); the segmenters are trained from scratch on GT depth, then frozen. "
        "mIoU averages over all classes (DFormer's convention). GeomPrompt has to learn from RGB "
        "alone what the segmenters took from depth; the alternatives section sets it beside "
        "the other ways to handle failing depth (an RGB-only model, modality dropout, ...).",
        "",
    ]
    for heading, table in demo_tables(all_results):
        parts += [f"### {heading}", "", table.to_markdown()]
    if streams:
        commands = {
            name: seg.get("stream", {}).get("commands", [])
            for name, seg in results["segmenters"].items()
        }
        parts += _stream_section(out, streams, commands, figures)
    if alternatives:
        parts += _alternatives_section(alternatives)
    parts += ["## Figures", ""]
    if not figures:
        parts.append("Not drawn: matplotlib is not installed (the [reports] extra draws them).")
    for name, path in drawn.items():
        if str(path).endswith(".png"):
            parts.append(f"![{name}]({Path(path).relative_to(out)})")
    parts += [
        "",
        "## Where the time went",
        "",
        tables.Table(
            "Wall time per step (seconds; the jobs run in parallel)",
            ["step", "seconds"],
            [[k, f"{v:.1f}"] for k, v in results["timings"].items()],
        ).to_markdown(),
        "",
        "## Commands that reproduce every number",
        "",
        "```bash",
        *results["commands"],
        "```",
        "",
    ]
    text = "\n".join(parts)
    return atomic_write(out / "report.md", lambda p: p.write_text(text))


def _stream_section(
    out: Path,
    streams: Sequence[dict[str, Any]],
    results_commands: dict[str, list[str]],
    figures: bool = True,
) -> list[str]:
    """The routing section: each segmenter's mixed-failure stream table and the commands behind
    it, and (``figures``) the figure."""
    from geomprompt.evaluation.routed.stream_eval import stream_markdown

    parts = [
        "## Depth-failure-aware routing: the mixed-failure stream",
        "",
        "Each test frame gets a condition drawn with a fixed seed (clean 0.3, depth missing 0.15, "
        "else one of the seven corruptions at a severity in [0.1, 1.0]); the router (fitted on "
        "validation scenes by `geomprompt fit-router`) picks the sensor depth, Recovery or "
        "GeomPrompt per frame (docs/routing.md).",
        "",
    ]
    for result in streams:
        parts += [f"### {result['segmenter']}", "", stream_markdown(result), ""]
        commands = results_commands.get(result["segmenter"], [])
        if commands:
            parts += ["```bash", *commands, "```", ""]
    if figures:
        from geomprompt.reports.stream_figure import stream_figure

        figure = stream_figure(list(streams), out / "figures" / "stream.png")
        parts += [f"![stream]({figure.relative_to(out)})", ""]
    return parts


def _alternatives_section(results: Sequence[dict[str, Any]]) -> list[str]:
    """Each segmenter's table of ``geomprompt alternatives`` with its summary in words."""
    from geomprompt.evaluation.alternatives import alternatives_markdown

    parts = [
        "## The alternatives: every way to handle failing depth, side by side",
        "",
        "The frozen model fed its sensor depth, zeros, GeomPrompt, Recovery or auto (the "
        "routing step's router); the frozen segmenter fine-tuned with modality dropout (half of "
        "the images without depth) or as an RGB-only model; and, on generated sequences, "
        "holding the last depth frame judged good (docs/alternatives.md).",
        "",
    ]
    for result in results:
        parts += [f"### {result['segmenter']}", "", alternatives_markdown(result), ""]
    return parts


def _machine() -> str:
    return f"{platform.machine()}, {os.cpu_count()} CPU cores"


def summary_lines(results: dict[str, Any], all_results: Sequence[dict[str, Any]]) -> list[str]:
    """The terminal summary: per segmenter the clean sources, the share of the gap GeomPrompt
    closes, the best control, and Recovery's gain at high severity."""
    label = {s: source_label(s) for s in source_names()}
    lines = ["", "geomprompt demo: summary (mIoU, test split)"]
    for name, seg in results["segmenters"].items():
        s = {k: v["miou"] for k, v in seg["depth_sources"].items()}
        c = tables.claims(all_results, name, HIGH_SEVERITY)
        share = c["gap_recovered"]
        share_text = "–" if share is None else f"{100 * share:.0f}%"
        best = c["best_control"]
        lines.append(
            f"  {name}: {' | '.join(f'{label[k]} {s[k]:.1f}' for k in _MAIN_SOURCES)} "
            f"({share_text} of the gap) | best control "
            f"{'–' if best is None else f'{best:.1f}'}"
        )
        gains = ", ".join(f"{k} {v:+.1f}" for k, v in c["recovery_high_gain"].items())
        lines.append(
            f"    {label['recovery']} vs {label['broken'].lower()} at severity "
            f"{HIGH_SEVERITY:g}: {gains or '–'}"
        )
    return lines

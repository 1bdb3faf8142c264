"""The demo's ``report.md`` and terminal summary (tables from ``results.json``, the paper's
figures from the individual result files)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

NAIVE = ("luminance", "canny", "laplacian", "scharr")


def checks(seg: dict[str, Any]) -> dict[str, Any]:
    """The paper's claims as measured numbers for one segmenter."""
    s = {k: v["miou"] for k, v in seg["depth_sources"].items()}
    gap = s["gt"] - s["zeros"]
    recovered = (s["geomprompt"] - s["zeros"]) / gap if gap > 0 else float("nan")
    best_naive = max(s[k] for k in NAIVE)
    high = [r for r in seg["robustness"] if r["severity"] >= 0.9]
    return {
        "gt_minus_zeros": gap,
        "gap_recovered": recovered,
        "geomprompt_minus_best_naive": s["geomprompt"] - best_naive,
        "recovery_gain_at_0.9": {
            r["corruption"]: r.get("recovery_miou", float("nan")) - r.get("broken_miou", 0.0)
            for r in high
        },
    }


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def tables_markdown(results: dict[str, Any]) -> str:
    segs = results["segmenters"]
    names = list(segs)
    labels = {
        "gt": "GT depth",
        "zeros": "RGB only (depth = 0)",
        "geomprompt": "GeomPrompt (ours)",
        "luminance": "Luminance grey",
        "canny": "Canny distance blend",
        "laplacian": "Laplacian edges",
        "scharr": "Scharr distance blend",
    }
    out = ["### Table 1: depth input vs mIoU / pixel accuracy (test split)", ""]
    rows = []
    for src in ("gt", "zeros", "geomprompt"):
        row = [labels[src]]
        for n in names:
            v = segs[n]["depth_sources"][src]
            row.append(f"{v['miou']:.1f} / {v['pixel_accuracy']:.1f}")
        rows.append(row)
    out += [_table(["depth input"] + [f"{n} mIoU / PA" for n in names], rows), ""]
    out += ["### Table 2: handcrafted pseudo-depth controls (mIoU)", ""]
    rows = [
        [labels[s]] + [f"{segs[n]['depth_sources'][s]['miou']:.1f}" for n in names]
        for s in ("zeros",) + NAIVE + ("geomprompt",)
    ]
    out += [_table(["depth input"] + names, rows), ""]
    out += ["### Table 3: GeomPrompt-Recovery vs the degraded depth (mIoU)", ""]
    rows = []
    for n in names:
        for r in segs[n]["robustness"]:
            b, rec = r.get("broken_miou"), r.get("recovery_miou")
            rows.append(
                [
                    n,
                    r["corruption"],
                    f"{r['severity']:.1f}",
                    f"{b:.1f}",
                    f"{rec:.1f}",
                    f"{rec - b:+.1f}",
                ]
            )
    out += [_table(["segmenter", "corruption", "severity", "broken", "recovery", "gain"], rows), ""]
    out += ["### The paper's claims, measured", ""]
    rows = []
    for n in names:
        c = checks(segs[n])
        gains = ", ".join(f"{k} {v:+.1f}" for k, v in c["recovery_gain_at_0.9"].items())
        rows.append(
            [
                n,
                f"{c['gt_minus_zeros']:.1f}",
                f"{100 * c['gap_recovered']:.0f}%",
                f"{c['geomprompt_minus_best_naive']:+.1f}",
                gains,
            ]
        )
    out += [
        _table(
            [
                "segmenter",
                "GT - zeros",
                "gap recovered by GeomPrompt",
                "GeomPrompt - best control",
                "recovery gain at 0.9",
            ],
            rows,
        )
    ]
    return "\n".join(out)


def write_demo_report(out: Path, results: dict[str, Any], all_results: list[dict]) -> Path:
    """Write ``out/report.md`` and the figures under ``out/figures``."""
    from geomprompt.reports import write_report
    from geomprompt.utils import atomic_write

    figures = write_report(all_results, out / "figures")
    parts = [
        "# geomprompt demo report",
        "",
        f"Data: `{results['data']}`; seed {results['seed']}; wall time {results['seconds']} s "
        f"on {_machine()}.",
        "The prompt modules use a randomly initialised ViT-Tiny/16 (no pretrained weights can "
        "be downloaded here); the segmenters are trained from scratch on GT depth, then frozen. "
        "mIoU averages over all classes (DFormer's convention). GeomPrompt has to learn from RGB "
        "alone what the segmenters took from depth: for how far RGB alone goes with the same "
        "images and schedule, train an RGB-only segmenter (`geomprompt train-segmenter ... "
        "--depth-input zeros`, not part of this timed run).",
        "",
        tables_markdown(results),
        "",
        "## Figures",
        "",
    ]
    for name, path in figures.items():
        if str(path).endswith(".png"):
            parts.append(f"![{name}]({Path(path).relative_to(out)})")
    parts += [
        "",
        "## Where the time went",
        "",
        _table(["step", "seconds"], [[k, f"{v:.1f}"] for k, v in results["timings"].items()]),
        "",
        "## Commands that reproduce every number",
        "",
        "```bash",
    ]
    parts += results["commands"] + ["```", ""]
    return atomic_write(out / "report.md", lambda p: p.write_text("\n".join(parts)))


def _machine() -> str:
    import os
    import platform

    return f"{platform.machine()}, {os.cpu_count()} CPU cores"


def summary_lines(results: dict[str, Any]) -> list[str]:
    lines = ["", "geomprompt demo: summary (mIoU, test split)"]
    for name, seg in results["segmenters"].items():
        s = {k: v["miou"] for k, v in seg["depth_sources"].items()}
        c = checks(seg)
        lines.append(
            f"  {name}: GT {s['gt']:.1f} | zeros {s['zeros']:.1f} | GeomPrompt "
            f"{s['geomprompt']:.1f} ({100 * c['gap_recovered']:.0f}% of the gap) | best control "
            f"{max(s[k] for k in NAIVE):.1f}"
        )
        gains = ", ".join(f"{k} {v:+.1f}" for k, v in c["recovery_gain_at_0.9"].items())
        lines.append(f"    Recovery vs broken depth at severity 0.9: {gains}")
    return lines

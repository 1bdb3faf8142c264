"""The paper's tables from evaluation result JSONs, as Markdown and LaTeX.

Tables of "GeomPrompt" (CVPR 2026 workshop): Table 1 (main comparison: GT depth,
RGB-only, DA2, DA2 [Hypersim], Metric3Dv2, GeomPrompt; mIoU and pixel accuracy per segmenter),
the naive-controls table (RGB-only, luminance, Laplacian, Scharr, Canny, GeomPrompt; mIoU),
Table 3 (GeomPrompt-Recovery's mIoU gain over the degraded depth: mean over severities and at
high severity) and the training ablations (mIoU and the change against the full model). Beyond
the paper: every cell of a robustness sweep (:func:`robustness_table`) and the paper's claims as
measured numbers (:func:`claims_table`), which the demo reports. Rows and labels of depth
sources come from the registry :mod:`geomprompt.baselines.sources`.

Inputs are the dicts written by ``geomprompt eval`` / ``geomprompt sweep``. When several results
match one cell, the one over the most images wins (then the later one). mIoU is the mean over
all classes (DFormer's convention) unless ``metric="miou_present"`` is asked for.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from geomprompt.baselines.sources import source_label, source_names

__all__ = [
    "Table",
    "ablation_table",
    "claims",
    "claims_table",
    "load_results",
    "main_table",
    "naive_table",
    "recovery_gains",
    "recovery_table",
    "robustness_rows",
    "robustness_table",
]


def _rows(*names: str) -> tuple[tuple[str, str], ...]:
    """``(source, label)`` rows, labels from the depth-source registry."""
    return tuple((name, source_label(name)) for name in names)


#: Table 1: the references, the depth estimators, GeomPrompt.
MAIN_ROWS = _rows("gt", "zeros", *source_names("estimator"), "geomprompt")
#: The naive-controls table: RGB only, the handcrafted controls, GeomPrompt.
NAIVE_ROWS = _rows("zeros", *source_names("control"), "geomprompt")
CORRUPTION_NAMES = {
    "quantize": "Quantization",
    "hole": "Holes",
    "dropout": "Dropout",
    "noise": "Noise",
    "blur": "Blur",
    "banding": "Banding",
    "scale_shift": "Scale shift",
}
_DASH = "–"


@dataclass
class Table:
    """A table with an optional row of column groups (``(title, span)``), bold cells marked."""

    title: str
    columns: list[str]
    rows: list[list[str]]
    groups: list[tuple[str, int]] = field(default_factory=list)
    bold: set[tuple[int, int]] = field(default_factory=set)
    rules_after: set[int] = field(default_factory=set)
    note: str = ""

    def to_markdown(self) -> str:
        def cell(r: int, c: int, v: str) -> str:
            return f"**{v}**" if (r, c) in self.bold else v

        columns = list(self.columns)
        if self.groups:
            names, col = [], 1
            for title, span in self.groups:
                names += [f"{title} {columns[col + i]}" for i in range(span)]
                col += span
            columns = [columns[0], *names]
        lines = [f"**{self.title}**", "", "| " + " | ".join(columns) + " |"]
        lines.append("|" + "|".join(["---"] + [":-:"] * (len(columns) - 1)) + "|")
        for r, row in enumerate(self.rows):
            lines.append("| " + " | ".join(cell(r, c, v) for c, v in enumerate(row)) + " |")
        if self.note:
            lines += ["", self.note]
        return "\n".join(lines) + "\n"

    def to_latex(self) -> str:
        def esc(v: str) -> str:
            v = v.replace("&", r"\&").replace("%", r"\%").replace("_", r"\_").replace("–", "--")
            for symbol, tex in (("★", r"$\bigstar$"), ("≥", r"$\geq$"), ("Δ", r"$\Delta$")):
                v = v.replace(symbol, tex)
            return v

        def cell(r: int, c: int, v: str) -> str:
            return f"\\textbf{{{esc(v)}}}" if (r, c) in self.bold else esc(v)

        spec = "l" + "c" * (len(self.columns) - 1)
        out = [r"\begin{table}[t]", r"\centering", r"\small", f"\\caption{{{esc(self.title)}}}"]
        out += [f"\\begin{{tabular}}{{{spec}}}", r"\toprule"]
        if self.groups:
            heads, rules, col = [""], [], 2
            for title, span in self.groups:
                heads.append(f"\\multicolumn{{{span}}}{{c}}{{\\textbf{{{esc(title)}}}}}")
                rules.append(f"\\cmidrule(lr){{{col}-{col + span - 1}}}")
                col += span
            out += [" & ".join(heads) + r" \\", " ".join(rules)]
        out.append(" & ".join(f"\\textbf{{{esc(c)}}}" for c in self.columns) + r" \\")
        out.append(r"\midrule")
        for r, row in enumerate(self.rows):
            out.append(" & ".join(cell(r, c, v) for c, v in enumerate(row)) + r" \\")
            if r in self.rules_after:
                out.append(r"\midrule")
        out += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
        return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- loading
def _is_result(obj: Any) -> bool:
    return isinstance(obj, dict) and "miou" in obj and "depth_source" in obj


#: Keys every result needs and keys that must be numbers (``None`` allowed) where present.
_NEEDED = ("segmenter", "depth_source", "miou")
_NUMBERS = ("miou", "miou_present", "pixel_accuracy", "mean_accuracy", "severity")


def _check_result(file: Path, r: dict[str, Any]) -> None:
    """A result as ``geomprompt eval`` / ``sweep`` write it, else a ``ValueError`` naming the
    file and the key."""
    missing = [k for k in _NEEDED if r.get(k) in (None, "")]
    if missing:
        raise ValueError(
            f"result {file} has no {', '.join(repr(k) for k in missing)}; expected a JSON as "
            "`geomprompt eval` / `sweep` write it (write it again, or leave the file out)"
        )
    for key in _NUMBERS:
        value = r.get(key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))):
            raise ValueError(
                f"result {file}: {key!r} is {value!r}, expected a number; write the result "
                "again with `geomprompt eval`, or leave the file out"
            )


def load_results(
    paths: Iterable[str | os.PathLike], skipped: list[tuple[str, str]] | None = None
) -> list[dict[str, Any]]:
    """Result dicts from JSON files and folders (searched recursively). A file may hold one
    result or a list of them (``sweep.json``); other JSON files are skipped.

    Args:
        paths: result files and folders.
        skipped: when given, ``(file, why)`` is appended for every JSON file that was read past
            (unreadable, not JSON, or holding no eval / sweep result).
    """
    found: list[dict[str, Any]] = []
    seen: set[Path] = set()
    for p in paths:
        p = Path(p)
        if not p.exists():
            raise FileNotFoundError(f"{p} does not exist (expected result JSONs or a folder)")
        files = sorted(p.rglob("*.json")) if p.is_dir() else [p]
        for f in files:
            f = f.resolve()
            if f in seen:
                continue
            seen.add(f)
            why = None
            try:
                obj = json.loads(f.read_text())
            except json.JSONDecodeError as err:
                why = f"not valid JSON ({err})"
            except UnicodeDecodeError:
                why = "not a text file"
            except OSError as err:
                why = f"cannot be read ({err.strerror or err})"
            if why is None:
                items = obj if isinstance(obj, list) else [obj]
                results = [item for item in items if _is_result(item)]
                for item in results:
                    _check_result(f, item)
                found += [{**item, "_file": str(f)} for item in results]
                if not results:
                    why = "holds no eval / sweep result (no 'miou' and 'depth_source' keys)"
            if why is not None and skipped is not None:
                skipped.append((str(f), why))
    return _dedupe(found)


def _key(r: dict[str, Any]) -> tuple:
    return (
        r.get("segmenter"),
        r.get("depth_source"),
        r.get("corruption"),
        None if r.get("severity") is None else round(float(r["severity"]), 4),
        r.get("label") or r.get("prompt_variant"),
        r.get("protocol"),
        r.get("num_images"),
        round(float(r["miou"]), 6),
    )


def _dedupe(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """A sweep's cell JSON and its ``sweep.json`` entry are the same result: keep one."""
    out: dict[tuple, dict[str, Any]] = {}
    for r in results:
        out.setdefault(_key(r), r)
    return list(out.values())


# ------------------------------------------------------------------------- selection
def _variant(r: dict[str, Any]) -> str:
    return str(r.get("label") or r.get("prompt_variant") or "full")


def _pick(
    results: Sequence[dict[str, Any]],
    segmenter: str,
    source: str,
    corruption: str | None = None,
    severity: float | None = None,
    variant: str | None = "full",
) -> dict[str, Any] | None:
    best = None
    for r in results:
        if r.get("segmenter") != segmenter or r.get("depth_source") != source:
            continue
        if r.get("corruption") != corruption:
            continue
        if severity is not None and abs(float(r.get("severity") or -1) - severity) > 1e-6:
            continue
        if source == "geomprompt" and variant is not None and _variant(r) != variant:
            continue
        if best is None or int(r.get("num_images", 0)) >= int(best.get("num_images", 0)):
            best = r
    return best


def _segmenters(results: Sequence[dict[str, Any]]) -> list[str]:
    names = {str(r["segmenter"]) for r in results if r.get("segmenter")}
    return sorted(names, key=lambda n: (not n.startswith("dformer"), n))


def _pretty(segmenter: str) -> str:
    if segmenter.startswith("dformerv2_"):  # dformerv2_small -> DFormerv2-S (the paper's names)
        return f"DFormerv2-{segmenter.split('_', 1)[1][:1].upper()}"
    if segmenter.startswith("dformer_"):
        return f"DFormer-{segmenter.split('_', 1)[1].capitalize()}"
    if segmenter.startswith("geminifusion_"):
        return f"GeminiFusion {segmenter.split('_', 1)[1].replace('_', '-').upper()}"
    return segmenter


def _fmt(v: float | None, signed: bool = False) -> str:
    if v is None:
        return _DASH
    v = 0.0 if round(v, 1) == 0 else v  # no "-0.0"
    return f"{v:+.1f}" if signed else f"{v:.1f}"


def _protocol_text(r: dict[str, Any]) -> str:
    settings = r.get("protocol_settings") or {}
    scales = settings.get("scales")
    extra = ""
    if scales is not None:
        extra = f" (scales {','.join(f'{float(v):g}' for v in scales)}"
        extra += ", flip)" if settings.get("flip") else ")"
    return f"{r.get('protocol')}{extra}"


def _bold_best(table: Table, rows: Sequence[int], columns: Sequence[int]) -> None:
    for c in columns:
        vals = [(float(table.rows[r][c]), r) for r in rows if table.rows[r][c] != _DASH]
        if vals:
            top = max(v for v, _ in vals)
            table.bold |= {(r, c) for v, r in vals if v == top}


def _source_table(
    results: Sequence[dict[str, Any]],
    rows: Sequence[tuple[str, str]],
    title: str,
    fields: Sequence[tuple[str, str]],
    metric: str,
    upper_bound: str | None,
) -> Table:
    clean = [r for r in results if r.get("corruption") is None]
    segs = _segmenters(clean)
    cols = ["Method"] + [label for _ in segs for _, label in fields]
    table = Table(title, cols, [], groups=[(_pretty(s), len(fields)) for s in segs])
    for source, label in rows:
        row = ["★ " + label if source == "geomprompt" else label]
        for s in segs:
            r = _pick(clean, s, source)
            for key, _ in fields:
                key = metric if key == "miou" else key
                row.append(_fmt(None if r is None else float(r[key])))
        table.rows.append(row)
    body = [i for i, (src, _) in enumerate(rows) if src != upper_bound]
    _bold_best(table, body, range(1, len(cols)))
    if upper_bound is not None and rows and rows[0][0] == upper_bound:
        table.rules_after.add(0)
    protos = sorted({f"{_pretty(r['segmenter'])}: {_protocol_text(r)}" for r in clean})
    table.note = f"{metric} in percent; protocols: {', '.join(protos) or _DASH}."
    return table


def main_table(
    results: Sequence[dict[str, Any]],
    metric: str = "miou",
    sources: Sequence[str] | None = None,
) -> Table:
    """Table 1: every depth source of the main comparison, mIoU and PA per segmenter (GT depth is
    the upper bound; the best other value per column is bold). ``sources``: only these rows, in
    this order (default: the paper's, :data:`MAIN_ROWS`)."""
    return _source_table(
        results,
        MAIN_ROWS if sources is None else _rows(*sources),
        "Evaluation with missing depth (GT depth is an upper bound)",
        (("miou", "mIoU"), ("pixel_accuracy", "PA")),
        metric,
        "gt",
    )


def naive_table(results: Sequence[dict[str, Any]], metric: str = "miou") -> Table:
    """The naive depth-channel controls: mIoU per segmenter."""
    return _source_table(
        results, NAIVE_ROWS, "Naive pseudo-depth controls (mIoU)", (("miou", "mIoU"),), metric, None
    )


def recovery_gains(
    results: Sequence[dict[str, Any]], high_severity: float = 0.9, metric: str = "miou"
) -> list[dict[str, Any]]:
    """Per segmenter and corruption: ``mean_gain`` (mean over severities of recovery - broken),
    ``high_gain`` (mean gain over severities >= ``high_severity``), ``severities``."""
    out = []
    for s in _segmenters(results):
        for corruption in CORRUPTION_NAMES:
            gains: dict[float, float] = {}
            for r in results:
                if (
                    r.get("segmenter") != s
                    or r.get("depth_source") != "recovery"
                    or r.get("corruption") != corruption
                ):
                    continue
                sev = float(r["severity"])
                b = _pick(results, s, "broken", corruption, sev)
                if b is not None:
                    rec = _pick(results, s, "recovery", corruption, sev, None)
                    gains[sev] = float(rec[metric]) - float(b[metric])
            if not gains:
                continue
            high = [g for sev, g in gains.items() if sev >= high_severity - 1e-6]
            out.append(
                {
                    "segmenter": s,
                    "corruption": corruption,
                    "mean_gain": sum(gains.values()) / len(gains),
                    "high_gain": sum(high) / len(high) if high else None,
                    "severities": sorted(gains),
                }
            )
    return out


def recovery_table(
    results: Sequence[dict[str, Any]], high_severity: float = 0.9, metric: str = "miou"
) -> Table:
    """Table 3: GeomPrompt-Recovery's gain over the degraded depth per corruption."""
    gains = recovery_gains(results, high_severity, metric)
    segs = sorted({g["segmenter"] for g in gains})
    multi = len(segs) > 1
    cols = ["Degradation"] + (["Segmenter"] if multi else [])
    cols += ["Mean mIoU Gain", f"High-Severity Gain (s ≥ {high_severity:g})"]
    table = Table("Recovered gains across degradation types", cols, [])
    for g in gains:
        row = [CORRUPTION_NAMES[g["corruption"]]] + ([_pretty(g["segmenter"])] if multi else [])
        row += [_fmt(g["mean_gain"], True), _fmt(g["high_gain"], True)]
        table.rows.append(row)
    if gains:
        sev = gains[0]["severities"]
        table.note = (
            f"{metric} of recovery minus degraded depth, percentage points; mean over severities "
            f"{', '.join(f'{v:g}' for v in sev)}."
        )
    return table


def _corruption_order(names: Iterable[str]) -> list[str]:
    order = list(CORRUPTION_NAMES)
    return sorted(set(names), key=lambda c: (order.index(c) if c in order else len(order), c))


def robustness_rows(
    results: Sequence[dict[str, Any]], segmenter: str, metric: str = "miou"
) -> list[dict[str, Any]]:
    """One segmenter's sweep as rows ``{"corruption", "severity", "<source>_<metric>", ...}``
    (one key per corrupted-depth source, e.g. ``broken_miou``, ``recovery_miou``), sorted by
    corruption name, then severity."""
    corrupted = [r for r in results if r.get("corruption") and r.get("segmenter") == segmenter]
    cells = sorted({(str(r["corruption"]), round(float(r["severity"]), 3)) for r in corrupted})
    sources = list(dict.fromkeys(str(r["depth_source"]) for r in corrupted))
    rows = []
    for corruption, severity in cells:
        row: dict[str, Any] = {"corruption": corruption, "severity": severity}
        for source in sources:
            r = _pick(corrupted, segmenter, source, corruption, severity, None)
            if r is not None:
                row[f"{source}_{metric}"] = r[metric]
        rows.append(row)
    return rows


def robustness_table(results: Sequence[dict[str, Any]], metric: str = "miou") -> Table:
    """Every cell of the robustness sweep: degraded depth vs GeomPrompt-Recovery per corruption
    and severity, and the gain (the numbers behind the robustness figure and Table 3)."""
    segs = _segmenters([r for r in results if r.get("corruption")])
    multi = len(segs) > 1
    cols = (["Segmenter"] if multi else []) + ["Degradation", "Severity"]
    cols += [source_label("broken"), source_label("recovery"), "Gain"]
    table = Table(f"{source_label('recovery')} vs the degraded depth per severity", cols, [])
    for s in segs:
        rows = robustness_rows(results, s, metric)
        broken, recovery = f"broken_{metric}", f"recovery_{metric}"
        for corruption in _corruption_order(r["corruption"] for r in rows):
            for r in (r for r in rows if r["corruption"] == corruption):
                b, rec = r.get(broken), r.get(recovery)
                gain = None if b is None or rec is None else float(rec) - float(b)
                row = ([_pretty(s)] if multi else []) + [
                    CORRUPTION_NAMES.get(corruption, corruption),
                    f"{r['severity']:g}",
                    _fmt(None if b is None else float(b)),
                    _fmt(None if rec is None else float(rec)),
                    _fmt(gain, True),
                ]
                table.rows.append(row)
    table.note = f"{metric} in percent; gain = recovery - degraded depth, percentage points."
    return table


#: Smallest GT-minus-RGB-only gap (points) of which a recovered share is reported.
MIN_GAP = 1.0


def claims(
    results: Sequence[dict[str, Any]],
    segmenter: str,
    high_severity: float = 0.9,
    metric: str = "miou",
) -> dict[str, Any]:
    """The paper's claims as measured numbers for one segmenter (``None`` where a result is
    missing):

    * ``gt_minus_zeros``: what depth is worth to the frozen segmenter;
    * ``gap_recovered``: the fraction of that gap GeomPrompt closes from RGB alone (``None``
      when the gap is under :data:`MIN_GAP` points: a share of noise is no measurement);
    * ``best_control``, ``geomprompt_minus_best_control``: the best handcrafted control and
      GeomPrompt's margin over it;
    * ``recovery_high_gain``: corruption -> Recovery's gain over the degraded depth at
      severities >= ``high_severity`` (see :func:`recovery_gains`).
    """
    clean = [r for r in results if r.get("corruption") is None]

    def value(source: str) -> float | None:
        r = _pick(clean, segmenter, source)
        return None if r is None else float(r[metric])

    gt, zeros, prompt = value("gt"), value("zeros"), value("geomprompt")
    controls = [v for v in map(value, source_names("control")) if v is not None]
    gap = None if gt is None or zeros is None else gt - zeros
    recovered = None
    if gap is not None and gap >= MIN_GAP and prompt is not None and zeros is not None:
        recovered = (prompt - zeros) / gap
    best = max(controls) if controls else None
    gains = {
        g["corruption"]: g["high_gain"]
        for g in recovery_gains(results, high_severity, metric)
        if g["segmenter"] == segmenter and g["high_gain"] is not None
    }
    return {
        "gt_minus_zeros": gap,
        "gap_recovered": recovered,
        "best_control": best,
        "geomprompt_minus_best_control": None if prompt is None or best is None else prompt - best,
        "recovery_high_gain": gains,
    }


def claims_table(
    results: Sequence[dict[str, Any]], high_severity: float = 0.9, metric: str = "miou"
) -> Table:
    """:func:`claims` per segmenter: the gap depth makes, how much of it GeomPrompt recovers, its
    margin over the best handcrafted control and Recovery's gain at high severity."""
    gt, zeros, prompt = (source_label(s) for s in ("gt", "zeros", "geomprompt"))
    cols = [
        "Segmenter",
        f"{gt} - {zeros}",
        f"Gap recovered by {prompt}",
        f"{prompt} - best control",
        f"{source_label('recovery')} gain at s ≥ {high_severity:g}",
    ]
    table = Table("The paper's claims, measured", cols, [])
    for s in _segmenters(results):
        c = claims(results, s, high_severity, metric)
        recovered = c["gap_recovered"]
        gains = ", ".join(
            f"{CORRUPTION_NAMES.get(k, k)} {_fmt(c['recovery_high_gain'][k], True)}"
            for k in _corruption_order(c["recovery_high_gain"])
        )
        table.rows.append(
            [
                _pretty(s),
                _fmt(c["gt_minus_zeros"]),
                _DASH if recovered is None else f"{100 * recovered:.0f}%",
                _fmt(c["geomprompt_minus_best_control"], True),
                gains or _DASH,
            ]
        )
    table.note = (
        f"{metric} in percent; gap recovered = ({prompt} - {zeros}) / ({gt} - {zeros}); controls: "
        f"{', '.join(source_label(n) for n in source_names('control'))}."
    )
    return table


def ablation_table(results: Sequence[dict[str, Any]], metric: str = "miou") -> Table:
    """Training ablations: mIoU of each GeomPrompt variant and its change against ``full``."""
    clean = [
        r for r in results if r.get("depth_source") == "geomprompt" and r.get("corruption") is None
    ]
    segs = _segmenters(clean)
    cols = ["Variant"] + [c for _ in segs for c in ("mIoU", "Δ")]
    table = Table("Training ablations", cols, [], groups=[(_pretty(s), 2) for s in segs])
    variants = sorted({_variant(r) for r in clean}, key=lambda v: (v != "full", v))
    for v in variants:
        row = [v]
        for s in segs:
            r, base = _pick(clean, s, "geomprompt", variant=v), _pick(clean, s, "geomprompt")
            value = None if r is None else float(r[metric])
            delta = None if value is None or base is None else value - float(base[metric])
            row += [_fmt(value), _fmt(delta, True) if v != "full" else _DASH]
        table.rows.append(row)
    table.note = f"{metric} in percent; Δ = variant - full model."
    return table

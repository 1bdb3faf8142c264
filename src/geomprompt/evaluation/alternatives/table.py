"""The rows of ``geomprompt alternatives`` (mIoU per condition and cost), its Markdown table and
the summary in words, all computed from the numbers."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ROW_KEYS", "ROW_LABELS", "alternatives_markdown", "alternatives_summary", "build_rows"]

#: The rows, in order.
ROW_KEYS: tuple[str, ...] = (
    "sensor",
    "zeros",
    "geomprompt",
    "recovery",
    "auto",
    "modality_dropout",
    "rgb_only",
    "hold",
)
#: What each row is (the table's first column).
ROW_LABELS: dict[str, str] = {
    "sensor": "sensor depth as it comes (frozen RGB-D model)",
    "zeros": "missing-depth input always (frozen model, zeros)",
    "geomprompt": "GeomPrompt (prompt from RGB)",
    "recovery": "GeomPrompt-Recovery (repairs the depth)",
    "auto": "auto (router per frame)",
    "modality_dropout": "model retrained with modality dropout",
    "rgb_only": "RGB-only model, switched to",
    "hold": "hold the last good depth frame",
}
#: Short names of the rows in the summary lines.
SHORT: dict[str, str] = {
    "sensor": "sensor depth",
    "zeros": "zeros input",
    "geomprompt": "GeomPrompt",
    "recovery": "Recovery",
    "auto": "auto",
    "modality_dropout": "modality-dropout model",
    "rgb_only": "RGB-only model",
    "hold": "held depth",
}


def _training(cfg: Any) -> dict[str, dict[str, Any] | None]:
    from geomprompt.evaluation.alternatives.costs import (
        router_fit_seconds,
        run_training,
        sum_training,
    )

    none = {"steps": 0, "seconds": 0.0}
    gp, rec = run_training(cfg.prompt_checkpoint), run_training(cfg.recovery_checkpoint)
    fit = router_fit_seconds(cfg.router)
    return {
        "sensor": none, "zeros": none, "hold": none, "geomprompt": gp, "recovery": rec,
        "auto": sum_training(gp, rec, {"steps": 0, "seconds": fit or 0.0}),
        "modality_dropout": run_training(cfg.dropout_checkpoint),
        "rgb_only": run_training(cfg.rgb_only_checkpoint),
    }  # fmt: skip


def _parameters(mods: Any, extras: Any) -> dict[str, int]:
    from geomprompt.evaluation.alternatives.costs import parameter_count

    gp, rec = parameter_count(mods.prompt), parameter_count(mods.recovery)
    return {
        "sensor": 0, "zeros": 0, "hold": 0, "geomprompt": gp, "recovery": rec, "auto": gp + rec,
        "modality_dropout": 0,  # it replaces the deployed model
        "rgb_only": parameter_count(extras.rgb_only),  # a second model kept beside the RGB-D one
    }  # fmt: skip


def build_rows(
    cfg: Any, mods: Any, extras: Any, sums: dict[str, dict[str, np.ndarray]]
) -> list[dict[str, Any]]:
    """One record per row present: ``{"key", "label", "miou": {column: float | None},
    "extra_parameters", "extra_memory_mib", "extra_training", "changes_deployed_model"}``.

    Args:
        cfg: the :class:`~geomprompt.evaluation.alternatives.AlternativesConfig`.
        mods, extras: the loaded modules and the extra segmenters.
        sums: ``{column: {row: (K,K) confusion summed over the column's frames}}``.
    """
    from geomprompt.evaluation.alternatives.costs import fp32_mib
    from geomprompt.routing.policy import miou_of

    present = {row for cells in sums.values() for row in cells}
    params, training = _parameters(mods, extras), _training(cfg)
    rows = []
    for key in ROW_KEYS:
        if key not in present:
            continue
        miou = {
            col: (round(miou_of(cells[key]), 2) if key in cells else None)
            for col, cells in sums.items()
        }
        rows.append(
            {
                "key": key,
                "label": ROW_LABELS[key],
                "miou": miou,
                "extra_parameters": params[key],
                "extra_memory_mib": fp32_mib(params[key]),
                "extra_training": training[key],
                "changes_deployed_model": key == "modality_dropout",
            }
        )
    return rows


def _column_words(column: str) -> str:
    if column == "clean":
        return "clean depth"
    if column == "missing":
        return "missing depth"
    if column == "sequences":
        return "sequences"
    kind, _, severity = column.partition(" ")
    return f"{kind} at {severity}"


def _diff(d: float) -> str:
    """A difference of mIoU, to one decimal (two where one would show 0.0)."""
    return f"{d:+.2f}" if abs(d) < 0.05 else f"{d:+.1f}"


def alternatives_summary(result: dict[str, Any]) -> list[str]:
    """Per condition: the best row and its mIoU, GeomPrompt's and auto's difference to it, and
    the rows GeomPrompt loses to (one line each, from the numbers)."""
    lines = []
    rows = {r["key"]: r for r in result["rows"]}
    for col in result["conditions"]:
        cells = {k: r["miou"].get(col) for k, r in rows.items() if r["miou"].get(col) is not None}
        if not cells:
            continue
        best = max(cells, key=lambda k: (cells[k], -ROW_KEYS.index(k)))
        line = f"{_column_words(col)}: best {SHORT[best]} {cells[best]:.1f}"
        diffs = [
            f"{SHORT[k]} {cells[k]:.1f} ({_diff(cells[k] - cells[best])})"
            for k in ("geomprompt", "auto")
            if k in cells and k != best
        ]
        if diffs:
            line += "; " + ", ".join(diffs)
        gp = cells.get("geomprompt")
        if gp is not None:
            beat = [k for k in cells if k != "geomprompt" and cells[k] > gp]
            if beat:
                line += "; GeomPrompt loses to " + ", ".join(
                    f"{SHORT[k]} ({_diff(cells[k] - gp)})" for k in beat
                )
            else:
                line += "; no alternative beats GeomPrompt here"
        lines.append(line)
    return lines


def _count(n: int) -> str:
    if n >= 1e6:
        return f"{n / 1e6:.1f}M"
    if n >= 1e3:
        return f"{n / 1e3:.1f}k"
    return str(n)


def _training_text(t: dict[str, Any] | None) -> str:
    if t is None:
        return "unknown"
    if t["steps"] == 0 and t["seconds"] == 0:
        return "none"
    hours = t["seconds"] / 3600
    time_text = f"{hours:.1f} h" if hours >= 1 else f"{t['seconds'] / 60:.1f} min"
    return f"{t['steps']:,} steps, {time_text}"


def alternatives_markdown(result: dict[str, Any]) -> str:
    """A header sentence, the table (rows x conditions, then the cost columns) and the summary
    lines (Markdown)."""
    cols = result["conditions"]
    frames = result["frames"]
    seq = (
        f"; the sequences column: {frames['sequences']} frames of {result.get('sequences')}"
        if "sequences" in frames
        else ""
    )
    first = next(iter(frames.values()))
    lines = [
        f"Alternatives when depth fails: {result['segmenter']}, {first} images of "
        f"{result.get('data')} ({result.get('split')}), corruptions at severity "
        f"{result['severity']:g}{seq}; router: {result.get('router')} (chosen policy "
        f"{result['router_chosen']}); protocol {result.get('protocol')}. mIoU (%) over one "
        "confusion matrix per cell; — : does not apply.",
        "",
    ]
    head = ["alternative", *cols, "extra parameters", "extra memory (MiB, fp32 weights)",
            "extra training", "changes the deployed model"]  # fmt: skip
    lines += ["| " + " | ".join(head) + " |", "|---" * len(head) + "|"]
    for row in result["rows"]:
        cells = [row["label"]]
        cells += ["—" if row["miou"].get(c) is None else f"{row['miou'][c]:.2f}" for c in cols]
        cells += [
            _count(row["extra_parameters"]),
            f"{row['extra_memory_mib']:.1f}",
            _training_text(row["extra_training"]),
            "yes" if row["changes_deployed_model"] else "no",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    summary = alternatives_summary(result)
    if summary:
        lines += ["", *(f"- {s}" for s in summary)]
    return "\n".join(lines)

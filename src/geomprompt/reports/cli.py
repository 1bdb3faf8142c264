"""``geomprompt report``: the paper's tables and figures from result JSONs."""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass

from geomprompt.config import (
    add_config_arguments,
    config_from_args,
    force_field,
    option,
    out_field,
    segmenter_field,
    write_config,
)


@dataclass
class ReportConfig:
    """``geomprompt report``: tables.md, tables.tex and figures from eval / sweep results."""

    results: list[str] = option(
        [], "result JSONs (eval / sweep) or folders of them", positional=True, metavar="RESULT"
    )
    out: str | None = out_field("folder for tables.md, tables.tex, figures and config.yaml")
    force: bool = force_field()
    metric: str = option(
        "miou",
        "miou: mean over all classes (DFormer); miou_present: over present classes (authors)",
        choices=("miou", "miou_present"),
    )
    high_severity: float = option(0.9, "'high severity' = severities >= this")
    segmenter: str | None = segmenter_field(help="segmenter drawn in the figures (none: the first)")
    rows: int = option(4, "images in the qualitative grid")

    def check(self) -> None:
        """Ranges of the settings (see :func:`geomprompt.config.check_config`)."""
        from geomprompt import checks as c

        c.in_range(self, 0, 1, "high_severity")
        c.at_least(self, 1, "rows")


def _add(p: argparse.ArgumentParser) -> None:
    add_config_arguments(p, ReportConfig)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from geomprompt.extras import require
    from geomprompt.reports import write_report
    from geomprompt.reports.tables import load_results

    cfg = config_from_args(args, ReportConfig)
    require("matplotlib", "geomprompt report (its figures)")
    if not cfg.results:
        raise ValueError("name at least one result JSON or folder (geomprompt report RESULT ...)")
    if Path(cfg.out).exists() and not Path(cfg.out).is_dir():
        raise ValueError(f"--out {cfg.out} is a file; expected a folder for the tables")
    skipped: list[tuple[str, str]] = []
    results = load_results(cfg.results, skipped)
    for file, why in skipped[:10]:
        print(f"geomprompt report: skipped {file}: {why}", file=sys.stderr)
    if len(skipped) > 10:
        print(f"geomprompt report: ... and {len(skipped) - 10} more skipped", file=sys.stderr)
    if not results:
        raise ValueError(
            f"none of the {len(skipped)} JSON file(s) under {', '.join(cfg.results)} is an eval "
            "or sweep result (see the skipped files above); pass the JSONs that `geomprompt "
            "eval` / `sweep` wrote"
        )
    segmenters = sorted({str(r.get("segmenter")) for r in results})
    if cfg.segmenter is not None and cfg.segmenter not in segmenters:
        raise ValueError(
            f"--segmenter {cfg.segmenter}: no result of it among the {len(results)} results; "
            f"they hold {', '.join(segmenters)}"
        )
    written = write_report(results, cfg.out, cfg.metric, cfg.high_severity, cfg.segmenter, cfg.rows)
    write_config(cfg, Path(cfg.out) / "config.yaml")
    print(f"{len(results)} results")
    for name, path in written.items():
        print(f"  {name}: {path}")
    if "tables.md" in written:
        print()
        print(written["tables.md"].read_text())
    return 0


COMMANDS = {"report": ("the paper's tables and figures from result JSONs", _add, _run)}

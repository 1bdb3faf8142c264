"""``geomprompt report``: the paper's tables and figures from result JSONs."""

from __future__ import annotations

import argparse


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("results", nargs="+", help="result JSONs (eval / sweep) or folders of them")
    p.add_argument("--out", required=True, help="folder for tables.md, tables.tex and figures")
    p.add_argument(
        "--metric",
        default="miou",
        choices=("miou", "miou_present"),
        help="miou: mean over all classes (DFormer); miou_present: over present classes (authors)",
    )
    p.add_argument(
        "--high-severity", type=float, default=0.9, help="'high severity' = severities >= this"
    )
    p.add_argument("--segmenter", help="segmenter drawn in the figures (default: the first)")
    p.add_argument("--rows", type=int, default=4, help="images in the qualitative grid")


def _run(args: argparse.Namespace) -> int:
    from geomprompt.reports import write_report
    from geomprompt.reports.tables import load_results

    results = load_results(args.results)
    written = write_report(
        results, args.out, args.metric, args.high_severity, args.segmenter, args.rows
    )
    print(f"{len(results)} results")
    for name, path in written.items():
        print(f"  {name}: {path}")
    if "tables.md" in written:
        print()
        print(written["tables.md"].read_text())
    return 0


COMMANDS = {"report": ("the paper's tables and figures from result JSONs", _add, _run)}

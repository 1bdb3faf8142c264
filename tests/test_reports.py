"""Report tables and figures from result JSONs (the structure of the paper's Tables 1-3, the
robustness figure, the ablation bars and the qualitative grid)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from geomprompt.reports import write_report
from geomprompt.reports.figures import (
    ablation_figure,
    qualitative_grid,
    robustness_figure,
)
from geomprompt.reports.tables import (
    ablation_table,
    load_results,
    main_table,
    naive_table,
    recovery_gains,
    recovery_table,
)

DF, GF = "dformer_base", "geminifusion_mit_b3"
SEVERITIES = [0.1, 0.3, 0.5, 0.7, 0.9]


def _r(seg, source, miou, pa=80.0, corruption=None, severity=None, n=10, **extra):
    return {
        "miou": miou,
        "pixel_accuracy": pa,
        "mean_accuracy": 60.0,
        "iou_per_class": {},
        "num_images": n,
        "depth_source": source,
        "segmenter": seg,
        "protocol": "dformer" if seg == DF else "geminifusion",
        "corruption": corruption,
        "severity": severity,
        "miou_present": miou + 1.0,
        **extra,
    }


def _paper_like() -> list[dict]:
    rows = []
    for seg, values in {
        DF: {"gt": 51.2, "zeros": 41.7, "da2": 44.0, "da2-metric-indoor": 47.5,
             "metric3d": 46.6, "geomprompt": 47.8, "luminance": 25.4, "laplacian": 40.3,
             "scharr": 39.8, "canny": 38.6},
        GF: {"gt": 52.7, "zeros": 43.4, "da2": 47.7, "da2-metric-indoor": 44.5,
             "metric3d": 46.6, "geomprompt": 46.4},
    }.items():  # fmt: skip
        for source, miou in values.items():
            rows.append(_r(seg, source, miou, pa=70 + miou / 5, prompt_variant="full"))
    rows.append(_r(DF, "zeros", 10.0, n=2))  # a smaller run of the same cell loses
    for variant, drop in {"frozen ViT": 3.5, "no low-pass": 0.2, "constant s=80": 1.4}.items():
        rows.append(_r(DF, "geomprompt", 47.8 - drop, prompt_variant=variant))
    for corruption, gain in {"quantize": 1.0, "noise": 2.0}.items():
        for i, s in enumerate(SEVERITIES):
            broken = 45.0 - 10 * s
            rows.append(_r(DF, "broken", broken, corruption=corruption, severity=s))
            rows.append(_r(DF, "recovery", broken + gain + i, corruption=corruption, severity=s))
    return rows


def test_main_table_structure_and_bold() -> None:
    t = main_table(_paper_like())
    assert [r[0] for r in t.rows] == [
        "GT Depth", "RGB-only", "DA2", "DA2 [Hypersim]", "Metric3Dv2", "★ GeomPrompt",
    ]  # fmt: skip
    assert t.columns == ["Method", "mIoU", "PA", "mIoU", "PA"]
    assert t.groups == [("DFormer-Base", 2), ("GeminiFusion MIT-B3", 2)]
    assert t.rows[0][1:3] == ["51.2", f"{70 + 51.2 / 5:.1f}"]
    assert t.rows[1][1] == "41.7"  # the 10-image run wins over the 2-image one
    # best non-upper-bound: GeomPrompt on DFormer, DA2 on GeminiFusion (as in the paper)
    assert (5, 1) in t.bold and (2, 3) in t.bold and (0, 1) not in t.bold
    md = t.to_markdown()
    assert "| GT Depth | 51.2 |" in md and "**47.8**" in md and "DFormer-Base mIoU" in md
    tex = t.to_latex()
    assert r"\multicolumn{2}{c}{\textbf{DFormer-Base}}" in tex and r"\textbf{47.8}" in tex
    assert tex.count(r"\midrule") == 2  # header rule and the rule under the upper bound
    assert r"$\bigstar$ GeomPrompt" in tex and "★" not in tex


def test_naive_table() -> None:
    t = naive_table(_paper_like())
    assert [r[0] for r in t.rows][1:5] == ["Luminance Gray", "Laplacian Edges", "Scharr", "Canny"]
    assert t.rows[1][1:] == ["25.4", "–"]  # no GeminiFusion luminance result
    assert (5, 1) in t.bold and (5, 2) in t.bold


def test_recovery_gains_mean_and_high_severity() -> None:
    gains = {g["corruption"]: g for g in recovery_gains(_paper_like())}
    # gain at severity index i is base + i: mean base + 2, high (s >= 0.9) base + 4
    assert gains["quantize"]["mean_gain"] == pytest.approx(3.0)
    assert gains["quantize"]["high_gain"] == pytest.approx(5.0)
    assert gains["noise"]["mean_gain"] == pytest.approx(4.0)
    assert recovery_gains(_paper_like(), high_severity=0.7)[0]["high_gain"] == pytest.approx(4.5)
    t = recovery_table(_paper_like())
    assert t.rows == [["Quantization", "+3.0", "+5.0"], ["Noise", "+4.0", "+6.0"]]
    assert "High-Severity" in t.columns[-1]


def test_ablation_table() -> None:
    t = ablation_table(_paper_like())
    rows = {r[0]: r for r in t.rows}
    assert t.rows[0][0] == "full" and rows["full"][1] == "47.8"
    assert rows["frozen ViT"][1:3] == ["44.3", "-3.5"]
    assert rows["no low-pass"][2] == "-0.2"
    assert rows["frozen ViT"][3] == "–"  # no GeminiFusion ablations


def test_metric_choice() -> None:
    t = main_table(_paper_like(), metric="miou_present")
    assert t.rows[0][1] == "52.2"


def test_load_results_dedupes_sweep_cells(tmp_path: Path) -> None:
    rows = _paper_like()
    (tmp_path / "cells").mkdir()
    for i, r in enumerate(rows[:5]):
        (tmp_path / "cells" / f"{i}.json").write_text(json.dumps(r))
    (tmp_path / "sweep.json").write_text(json.dumps(rows[:5]))
    (tmp_path / "config.json").write_text(json.dumps({"model": "x"}))  # not a result
    (tmp_path / "broken.json").write_text("{not json")
    loaded = load_results([tmp_path])
    assert len(loaded) == 5
    with pytest.raises(FileNotFoundError):
        load_results([tmp_path / "missing"])


def _png(path: Path) -> tuple[int, int]:
    with Image.open(path) as img:
        assert img.format == "PNG"
        return img.size


def test_figures(tmp_path: Path) -> None:
    rows = _paper_like() + [_r(DF, "gt", 51.2)]
    w, h = _png(robustness_figure(rows, tmp_path / "rob.png"))
    assert w > h  # two panels side by side
    _png(ablation_figure(rows, tmp_path / "abl.png"))
    with pytest.raises(ValueError, match="sweep"):
        robustness_figure([_r(DF, "gt", 50.0)], tmp_path / "none.png")
    rng = np.random.default_rng(0)

    def ex(i):
        return {
            "index": i,
            "rgb": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
            "gt_depth": rng.integers(0, 255, (24, 32), dtype=np.uint8),
            "depth_view": rng.integers(0, 255, (24, 32), dtype=np.uint8),
            "label": rng.integers(0, 4, (24, 32)).astype(np.uint8),
            "prediction": rng.integers(0, 4, (24, 32)).astype(np.uint8),
        }

    examples = {"gt": [ex(0), ex(1)], "geomprompt": [ex(0), ex(1)], "zeros": [ex(1)]}
    _png(qualitative_grid(examples, tmp_path / "q.png"))


def test_write_report_and_cli(tmp_path: Path, capsys) -> None:
    from geomprompt.cli import main

    results = tmp_path / "results"
    results.mkdir()
    for i, r in enumerate(_paper_like()):
        (results / f"{i}.json").write_text(json.dumps(r))
    written = write_report(load_results([results]), tmp_path / "rep")
    assert {"tables.md", "tables.tex", "robustness.png", "ablations.png"} <= set(written)
    md = (tmp_path / "rep" / "tables.md").read_text()
    for title in ("Evaluation with missing depth", "Naive", "Recovered gains", "ablations"):
        assert title in md
    assert main(["report", str(results), "--out", str(tmp_path / "rep2")]) == 0
    assert "Recovered gains" in capsys.readouterr().out
    assert main(["report", str(tmp_path / "nothing"), "--out", str(tmp_path / "x")]) == 2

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


# ------------------------------------------------------------ the demo's tables
def _sweep_rows() -> list[dict]:
    rows = []
    for seg in (DF, GF):
        rows += [_r(seg, s, v) for s, v in {"gt": 50.0, "zeros": 30.0, "geomprompt": 40.0,
                                            "luminance": 35.0, "canny": 31.0}.items()]  # fmt: skip
        for corruption in ("noise", "quantize"):
            for sev in (0.1, 0.9):
                b = 45.0 - 10 * sev
                rows.append(_r(seg, "broken", b, corruption=corruption, severity=sev))
                rows.append(_r(seg, "recovery", b + 2, corruption=corruption, severity=sev))
    return rows


def test_main_table_with_chosen_sources() -> None:
    t = main_table(_sweep_rows(), sources=("gt", "zeros", "geomprompt"))
    assert [r[0] for r in t.rows] == ["GT Depth", "RGB-only", "★ GeomPrompt"]
    assert t.rows[2][1] == "40.0" and (2, 1) in t.bold and 0 in t.rules_after


def test_robustness_rows_and_table() -> None:
    from geomprompt.reports.tables import robustness_rows, robustness_table

    rows = robustness_rows(_sweep_rows(), DF)
    assert [(r["corruption"], r["severity"]) for r in rows] == [
        ("noise", 0.1), ("noise", 0.9), ("quantize", 0.1), ("quantize", 0.9)
    ]  # fmt: skip
    assert rows[0] == {"corruption": "noise", "severity": 0.1, "broken_miou": 44.0,
                       "recovery_miou": 46.0}  # fmt: skip
    t = robustness_table(_sweep_rows())
    assert t.columns == ["Segmenter", "Degradation", "Severity", "Degraded depth",
                         "GeomPrompt-Recovery", "Gain"]  # fmt: skip
    # DFormer first, corruptions in the paper's order (quantization before noise)
    assert t.rows[0] == ["DFormer-Base", "Quantization", "0.1", "44.0", "46.0", "+2.0"]
    assert len(t.rows) == 8 and t.rows[4][0] == "GeminiFusion MIT-B3"


def test_claims_and_claims_table() -> None:
    from geomprompt.reports.tables import claims, claims_table

    c = claims(_sweep_rows(), DF)
    assert c["gt_minus_zeros"] == pytest.approx(20.0)
    assert c["gap_recovered"] == pytest.approx(0.5)
    assert c["best_control"] == pytest.approx(35.0)
    assert c["geomprompt_minus_best_control"] == pytest.approx(5.0)
    assert c["recovery_high_gain"] == {"quantize": pytest.approx(2.0), "noise": pytest.approx(2.0)}
    t = claims_table(_sweep_rows())
    assert t.rows[0] == ["DFormer-Base", "20.0", "50%", "+5.0", "Quantization +2.0, Noise +2.0"]
    missing = claims([_r(DF, "gt", 50.0)], DF)
    assert missing["gap_recovered"] is None and missing["recovery_high_gain"] == {}
    assert claims_table([_r(DF, "gt", 50.0)]).rows[0][2:] == ["–", "–", "–"]
    # a gap under a point (depth unused, as the demo's DFormerv2: 31.7 vs 31.6) gives no share
    flat = [_r(DF, "gt", 31.7), _r(DF, "zeros", 31.6), _r(DF, "geomprompt", 31.64)]
    assert claims(flat, DF)["gap_recovered"] is None
    edge = [_r(DF, "gt", 31.0), _r(DF, "zeros", 30.0), _r(DF, "geomprompt", 30.5)]
    assert claims(edge, DF)["gap_recovered"] == pytest.approx(0.5)


# ---------------------------------------------- one registry of depth sources and files
def test_depth_source_registry_is_the_single_source() -> None:
    """Every list of depth sources (eval's choices, the handcrafted controls, the report tables'
    rows and labels, figure legends, the demo's sources) is read from one registry."""
    from geomprompt.baselines.handcrafted import HANDCRAFTED
    from geomprompt.baselines.sources import (
        GROUPS,
        SOURCES,
        source_info,
        source_label,
        source_names,
    )
    from geomprompt.demo import DEPTH_SOURCES as DEMO_SOURCES
    from geomprompt.evaluation.depth_sources import DEPTH_SOURCES
    from geomprompt.reports.tables import MAIN_ROWS, NAIVE_ROWS

    controls = source_names("control")
    assert controls == ("luminance", "laplacian", "scharr", "canny")  # the paper's table order
    assert tuple(HANDCRAFTED) == controls  # the implementations of exactly these
    assert list(DEPTH_SOURCES) == list(source_names())
    assert all(DEPTH_SOURCES[s.name] == s.description for s in SOURCES)
    assert NAIVE_ROWS == tuple((s, source_label(s)) for s in ("zeros", *controls, "geomprompt"))
    assert [s for s, _ in MAIN_ROWS][2:-1] == list(source_names("estimator"))
    assert all(label == source_label(s) for s, label in MAIN_ROWS)
    assert DEMO_SOURCES == ("gt", "zeros", "geomprompt", *controls)
    assert {s.group for s in SOURCES} == set(GROUPS)
    assert source_label("not-registered") == "not-registered"
    with pytest.raises(ValueError, match="unknown depth source"):
        source_info("nope")
    # no module spells the control list again
    import re

    import geomprompt

    root = Path(geomprompt.__file__).parent
    names = "|".join(controls)
    pattern = re.compile(rf"[\"']({names})[\"']")
    spelled = [
        str(p.relative_to(root))
        for p in root.rglob("*.py")
        if p.relative_to(root).as_posix() != "baselines/sources.py"
        and pattern.search(p.read_text())
    ]
    assert spelled == [], spelled


def test_figure_legends_use_the_registry_labels() -> None:
    from geomprompt.reports import figures

    assert set(figures._SOURCE_STYLE) == {"broken", "recovery"}
    assert set(figures._REFERENCE_STYLE) == {"gt", "zeros"}
    assert all(len(style) == 2 for style in figures._SOURCE_STYLE.values())  # no labels here


def test_official_file_names_come_from_one_table() -> None:
    from geomprompt.models.official import (
        OFFICIAL_CHECKPOINTS,
        official_filename,
        official_filenames,
    )

    assert official_filename("dformer_base") == "SUNRGBD_DFormer_Base.pth"
    assert official_filename("dformer_large", "nyuv2") == "NYUv2_DFormer_Large.pth"
    assert official_filename("dformer_tiny", "cityscapes") is None
    assert official_filenames("geminifusion") == {
        "geminifusion_mit_b3": "mit-b3.pth.tar",
        "geminifusion_mit_b5": "mit_b5.pth.tar",
    }
    assert len(official_filenames("dformer")) == 4
    assert {official_filename(c.model, c.dataset) for c in OFFICIAL_CHECKPOINTS.values()} == {
        c.filename for c in OFFICIAL_CHECKPOINTS.values()
    }


def test_qualitative_grid_shows_the_main_comparison_only(tmp_path: Path) -> None:
    from geomprompt.reports import _examples

    rng = np.random.default_rng(1)
    rows = []
    for source in ("luminance", "geomprompt", "gt", "canny"):
        path = tmp_path / f"{source}.examples.npz"
        arrays = {f"0_{k}": rng.integers(0, 4, (8, 8)).astype(np.uint8)
                  for k in ("label", "prediction", "gt_depth", "depth_view")}  # fmt: skip
        np.savez(path, **arrays, **{"0_index": np.array(0)})
        rows.append(_r(DF, source, 40.0, examples_file=str(path)))
    assert list(_examples(rows, None)) == ["gt", "geomprompt"]

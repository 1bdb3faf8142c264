"""``geomprompt sweep`` killed for real (``SIGKILL``) and run again: it resumes.

The test starts the command in a subprocess on a tiny dataset with a tiny DFormer and a tiny
Recovery, holds it once a number of cells drawn by the test have been written (see
:mod:`holding`), kills it, reads which cells are finished from ``cells/``, runs the same command
again and checks that the second process reuses exactly the finished cells (its log says how
many; it writes only the others; the finished cells' files are untouched) and ends with the
results of a sweep that was never interrupted. A rerun with other settings computes the cells
again and says what differs.
"""

from __future__ import annotations

import json
import os
import random
import re
from pathlib import Path

import pytest
import torch

from geomprompt.cli import main
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from helpers import write_tiny_dataset
from holding import Held, hooks_folder

CORRUPTIONS = ("quantize", "dropout", "noise")
SEVERITIES = (0.2, 0.5, 0.8)
#: 1 reference (gt) + 3 corruptions x 3 severities x 2 sources (broken, recovery)
CELLS = 1 + len(CORRUPTIONS) * len(SEVERITIES) * 2
#: What a cell's numbers are (its timing, device and paths are not compared).
NUMBERS = ("miou", "miou_present", "pixel_accuracy", "mean_accuracy", "iou_per_class",
           "num_images", "num_pixels", "confusion_matrix")  # fmt: skip


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("sweep_world")
    torch.manual_seed(0)
    seg = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    recovery = create_model(
        "geomprompt_recovery_vits16", encoder="vit_tiny_patch16_224", image_size=64
    )
    with torch.no_grad():  # a correction that is not zero: Recovery's cells differ from broken
        for p in recovery.parameters():
            p.add_(0.05 * torch.randn_like(p))
    return {
        "data": write_tiny_dataset(root / "data", n_train=2, n_test=3, size=(64, 64)),
        "seg": save_pretrained(seg, root / "seg", task="segmenter"),
        "recovery": save_pretrained(
            recovery, root / "recovery", method="recovery", segmenter="dformer_tiny"
        ),
        "hooks": hooks_folder(root / "hooks"),
    }


@pytest.fixture
def draw():
    """A random generator whose seed is in every failure message (``GP_TEST_SEED`` replays)."""
    seed = int(os.environ.get("GP_TEST_SEED", random.randrange(1_000_000)))
    return random.Random(seed), f"GP_TEST_SEED={seed}"


def _args(world: dict[str, Path], out: Path) -> list[str]:
    return [
        "sweep", "--data", str(world["data"]), "--segmenter", "dformer_tiny",
        "--segmenter-checkpoint", str(world["seg"]), "--recovery-checkpoint",
        str(world["recovery"]), "--corruptions", ",".join(CORRUPTIONS), "--severities",
        ",".join(map(str, SEVERITIES)), "--references", "gt", "--protocol", "single",
        "--device", "cpu", "--workers", "0", "--no-progress", "--no-figure", "--out", str(out),
    ]  # fmt: skip


def _cells(out: Path) -> dict[str, tuple[int, bytes]]:
    """Finished cells: file name -> (mtime in ns, bytes)."""
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in (out / "cells").glob("*.json")}


def _numbers(out: Path) -> dict[str, dict]:
    cells = (json.loads(p.read_text()) for p in (out / "cells").glob("*.json"))
    return {
        f"{c['depth_source']}/{c['corruption']}/{c['severity']}": {k: c[k] for k in NUMBERS}
        for c in cells
    }


def _summary_numbers(out: Path) -> list[dict]:
    rows = json.loads((out / "sweep.json").read_text())
    keys = ("depth_source", "corruption", "severity", *NUMBERS[:-1])
    return [{k: r[k] for k in keys} for r in rows]


@pytest.mark.slow
def test_sweep_killed_after_some_cells_recomputes_only_the_others(world, draw, tmp_path):
    rng, seed = draw
    k = rng.randint(1, CELLS - 2)  # cells finished when it is killed
    why = f"(killed after {k} of {CELLS} cells; {seed})"
    out, ref_out = tmp_path / "sweep", tmp_path / "ref"
    py = ["-m", "geomprompt"]
    ref = Held([*py, *_args(world, ref_out)], tmp_path / "log.ref", world["hooks"], "cells")
    runs = [ref]
    try:
        first = Held(
            [*py, *_args(world, out)], tmp_path / "log.first", world["hooks"], "cells", after=k
        )
        runs.append(first)
        first.kill_when_held()
        finished = _cells(out)
        assert sorted(finished) == sorted(first.files_written()), why
        assert len(finished) == k, why
        assert not (out / "sweep.json").exists(), why

        second = Held([*py, *_args(world, out)], tmp_path / "log.second", world["hooks"], "cells")
        runs.append(second)
        said = second.finish()
        expected = f"sweep: {CELLS} cells: {k} reused from {out / 'cells'}"
        assert expected in said, f"{why}:\n{said}"
        assert f"{CELLS - k} to compute" in said, f"{why}:\n{said}"
        recomputed = second.files_written()
        assert len(recomputed) == CELLS - k, f"the rerun wrote {len(recomputed)} cells {why}"
        assert not set(recomputed) & set(finished), f"finished cells written again {why}"
        after = _cells(out)
        assert len(after) == CELLS, why
        for name, stamp in finished.items():
            assert after[name] == stamp, f"{name} was touched by the rerun {why}"

        ref.finish()
        assert len(ref.files_written()) == CELLS
        assert _numbers(out) == _numbers(ref_out), why
        assert _summary_numbers(out) == _summary_numbers(ref_out), why
    finally:
        for run in runs:
            run.close()


def test_sweep_rerun_with_other_settings_recomputes_and_says_why(world, tmp_path, capsys):
    args = _args(world, tmp_path / "sweep")
    args[args.index("--corruptions") + 1] = "noise"
    args[args.index("--severities") + 1] = "0.5"
    del args[args.index("--references") : args.index("--references") + 2]
    assert main(args) == 0
    cells = tmp_path / "sweep" / "cells"
    assert sorted(p.name for p in cells.iterdir()) == [
        "broken__noise__0.50.json",
        "recovery__noise__0.50.json",
    ]
    first = _cells(tmp_path / "sweep")
    assert "sweep: 2 cells: 0 reused" in capsys.readouterr().out
    # the same command again: nothing to compute, nothing written
    assert main(args) == 0
    out, err = capsys.readouterr()
    assert "sweep: 2 cells: 2 reused" in out and "0 to compute" in out and not err
    assert _cells(tmp_path / "sweep") == first
    # another seed: both cells again, with one warning line naming the difference
    assert main([*args, "--seed", "1"]) == 0
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if "warning" in line]
    assert len(lines) == 1, err
    assert re.search(r"geomprompt sweep: warning: 2 cell\(s\) in .* were made with other "
                     r"settings \(seed 0 -> 1\): computing them again", lines[0]), lines[0]  # fmt: skip
    assert "sweep: 2 cells: 0 reused" in out
    again = _cells(tmp_path / "sweep")
    assert all(again[name][0] != first[name][0] for name in first)
    # other Recovery weights (same path, retrained): only the Recovery cell is recomputed
    recovery = create_model(
        "geomprompt_recovery_vits16", encoder="vit_tiny_patch16_224", image_size=64
    )
    other = save_pretrained(
        recovery, tmp_path / "other_recovery", method="recovery", segmenter="dformer_tiny"
    )
    args[args.index("--recovery-checkpoint") + 1] = str(other)
    assert main([*args, "--seed", "1"]) == 0
    out, err = capsys.readouterr()
    assert "sweep: 2 cells: 1 reused" in out
    assert "1 cell(s)" in err and "recovery_weights" in err, err
    last = _cells(tmp_path / "sweep")
    assert last["broken__noise__0.50.json"] == again["broken__noise__0.50.json"]
    assert last["recovery__noise__0.50.json"] != again["recovery__noise__0.50.json"]

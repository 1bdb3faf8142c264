"""The core install runs without the extras: with every optional package hidden from the import
system, the core commands run and the others say in one line which extra to install."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from geomprompt.extras import EXTRAS, MissingExtraError, install_hint, missing_extra, require
from helpers import write_tiny_checkpoints, write_tiny_dataset

#: Every package that only an extra installs (tests hide them; they stay installed).
HIDDEN = ("openvino", "nncf", "onnx", "onnxruntime", "transformers", "tensorboard", "matplotlib")

#: Runs ``geomprompt`` commands in one interpreter where HIDDEN cannot be imported (a ``None``
#: in ``sys.modules`` is what Python reports as "not installed"), one result per command.
_RUNNER = textwrap.dedent(
    """
    import contextlib, io, json, sys
    sys.modules.update(dict.fromkeys({hidden!r}))
    from geomprompt.cli import main
    results = []
    for argv in json.loads(sys.argv[1]):
        err, out = io.StringIO(), io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            try:
                rc = main(argv)
            except SystemExit as exc:
                rc = exc.code
        results.append({{"rc": rc, "err": err.getvalue(), "out": out.getvalue()}})
    leaked = sorted(n for n in {hidden!r} if sys.modules.get(n) is not None)
    print(json.dumps({{"results": results, "leaked": leaked}}))
    """
)


def _run_hidden(argvs: list[list[str]], cwd: Path) -> tuple[list[dict], list[str]]:
    proc = subprocess.run(
        [sys.executable, "-c", _RUNNER.format(hidden=HIDDEN), json.dumps(argvs)],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    return report["results"], report["leaked"]


def test_require_names_the_extra(monkeypatch):
    for name in ("matplotlib", "matplotlib.pyplot"):  # as if never installed (nor imported)
        monkeypatch.setitem(sys.modules, name, None)
    with pytest.raises(
        MissingExtraError, match=r"matplotlib is not installed \(drawing needs it\).*\[reports\]"
    ):
        require("matplotlib.pyplot", "drawing")
    assert require("json", "anything").__name__ == "json"
    assert 'pip install -e ".[deploy]"' in install_hint("openvino.runtime")
    assert set(EXTRAS.values()) == {
        "deploy",
        "baselines",
        "train",
        "reports",
        "robot",
        "rerun",
        "app",
        "cluster",
        "realsense",
    }


def test_each_package_is_named_with_the_extra_that_installs_it():
    # read against pyproject.toml's extras: the package's distribution is in that extra's list
    import re

    tomllib = pytest.importorskip("tomllib", reason="Python 3.11 reads pyproject.toml")

    pyproject = Path(__file__).parents[1] / "pyproject.toml"
    extras = tomllib.loads(pyproject.read_text())["project"]["optional-dependencies"]
    dist = {"rerun": "rerun-sdk", "gradio_client": "gradio-client"}  # import name -> distribution
    norm = lambda name: re.sub(r"[-_.]+", "-", name).lower()  # noqa: E731
    for package, extra in EXTRAS.items():
        listed = {norm(re.split(r"[<>=!~;\[ ]", req, maxsplit=1)[0]) for req in extras[extra]}
        assert norm(dist.get(package, package)) in listed, (package, extra, sorted(listed))


def test_missing_extra_reads_only_optional_packages():
    assert "[baselines]" in missing_extra(ModuleNotFoundError("x", name="transformers.models"))
    assert missing_extra(ModuleNotFoundError("x", name="torchvision")) is None
    assert missing_extra(ValueError("not an import error")) is None


def test_core_commands_run_and_the_others_name_their_extra(tmp_path):
    data = write_tiny_dataset(tmp_path / "data", n_train=6, n_test=2, size=(32, 32))
    ckpt = write_tiny_checkpoints(tmp_path / "ckpt")
    image = tmp_path / "frame.png"
    Image.fromarray(np.full((32, 32, 3), 120, np.uint8)).save(image)
    common = ["--workers", "0", "--device", "cpu"]
    seg = ["--segmenter", "dformer_tiny"]
    evaluate = ["eval", "--data", str(data), *seg, "--segmenter-checkpoint", str(ckpt / "seg")]
    evaluate += ["--protocol", "single", "--no-progress", "--workers", "0"]
    runs = {
        "help": ["--help"],
        "train-segmenter": ["train-segmenter", "--data", str(data), *seg, "--crop", "32x32",
                            "--epochs", "1", "--batch-size", "2", "--effective-batch", "2",
                            "--out", str(tmp_path / "seg_run"), *common],
        "train": ["train", "--data", str(data), *seg, "--segmenter-checkpoint", str(ckpt / "seg"),
                  "--encoder", "vit_tiny_patch16_224", "--image-size", "64", "--crop", "32x32",
                  "--epochs", "1", "--batch-size", "2", "--effective-batch", "2",
                  "--out", str(tmp_path / "gp_run"), *common],
        "eval gt": [*evaluate, "--depth-source", "gt", "--out", str(tmp_path / "gt.json")],
        "eval zeros": [*evaluate, "--depth-source", "zeros", "--out", str(tmp_path / "z.json")],
        "eval geomprompt": [*evaluate, "--depth-source", "geomprompt", "--prompt-checkpoint",
                            str(ckpt / "prompt"), "--out", str(tmp_path / "gp.json")],
        "predict": ["predict", str(image), *seg, "--segmenter-checkpoint", str(ckpt / "seg"),
                    "--prompt-checkpoint", str(ckpt / "prompt"), "--out", str(tmp_path / "pred")],
        "export": ["export", "--prompt-checkpoint", str(ckpt / "prompt"), "--example-size",
                   "64x64", "--out", str(tmp_path / "graph.onnx")],
        "bench": ["bench", "--models", "geomprompt", "--fast-paths", "openvino_int8", "--runs",
                  "1", "--warmup", "0", "--size", "64x64", "--out", str(tmp_path / "b.json")],
        "eval da2": [*evaluate, "--depth-source", "da2", "--out", str(tmp_path / "da2.json")],
        "report": ["report", str(tmp_path / "gt.json"), "--out", str(tmp_path / "report")],
    }  # fmt: skip
    results, leaked = _run_hidden(list(runs.values()), tmp_path)
    got = dict(zip(runs, results))
    assert leaked == [], f"hidden packages were imported anyway: {leaked}"
    for name in ("help", "train-segmenter", "train", "eval gt", "eval zeros", "eval geomprompt"):
        assert got[name]["rc"] == 0, (name, got[name]["err"][-2000:])
    assert got["predict"]["rc"] == 0, got["predict"]["err"][-2000:]
    assert "COMMAND" in got["help"]["out"]
    assert (tmp_path / "gp_run" / "best").is_dir() and (tmp_path / "gt.json").is_file()
    train_notes = got["train"]["err"] + got["train"]["out"]
    assert "tensorboard" in train_notes and "[train]" in train_notes
    for name, extra in (("export", "deploy"), ("bench", "deploy"), ("eval da2", "baselines"),
                        ("report", "reports")):  # fmt: skip
        rc, err = got[name]["rc"], got[name]["err"]
        lines = [line for line in err.splitlines() if line.strip()]
        assert rc == 2, (name, err[-2000:])
        assert len(lines) == 1 and f"[{extra}]" in lines[0], (name, err[-2000:])
        assert f'pip install -e ".[{extra}]"' in lines[0], lines[0]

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
HIDDEN = ("openvino", "nncf", "onnx", "onnxruntime", "transformers", "tensorboard", "matplotlib",
          "rerun", "rosbags", "mcap", "gradio", "gradio_client")  # fmt: skip

#: Runs ``geomprompt`` commands in one interpreter where HIDDEN cannot be imported (a ``None``
#: in ``sys.modules`` is what Python reports as "not installed"), one result per command; then
#: the Python of ``sys.argv[2]``, whose ``extra`` dict joins the output.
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
    extra = {{}}
    exec(sys.argv[2])
    leaked = sorted(n for n in {hidden!r} if sys.modules.get(n) is not None)
    print(json.dumps({{"results": results, "leaked": leaked, "extra": extra}}))
    """
)

#: A tiny bench run (Depth Anything V2 among its rows) and the GPU check's tiny latency rows,
#: each with what it said on stderr (run by :data:`_RUNNER` with the packages hidden).
_BENCH_AND_GPU_CHECK = textwrap.dedent(
    """
    import importlib.util
    from geomprompt.benchmark.bench import run_bench
    from geomprompt.benchmark.config import BenchConfig

    tiny = {{"encoder": "vit_tiny_patch16_224", "image_size": 64, "residual_scale": 80.0}}
    cfg = BenchConfig(models=["geomprompt", "da2_vits"], size="64x64", runs=1, warmup=0,
                      compile=False, frame_threads=["none"], device="cpu")
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        report = run_bench(cfg, {{"geomprompt": {{"kwargs": tiny}}}},
                           lambda line: print(line, file=sys.stderr))
    extra["bench"] = {{"report": report, "err": err.getvalue()}}
    spec = importlib.util.spec_from_file_location("gpu_check", {script!r})
    gpu_check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gpu_check)
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        rows = gpu_check.check_latency(gpu_check.torch.device("cpu"), True, (64, 64), 1)
    extra["gpu_check"] = {{"rows": rows, "err": err.getvalue()}}
    """
).format(script=str(Path(__file__).resolve().parents[1] / "benchmarks" / "gpu_check.py"))


def _run_hidden(
    argvs: list[list[str]], cwd: Path, then: str = ""
) -> tuple[list[dict], list[str], dict]:
    proc = subprocess.run(
        [sys.executable, "-c", _RUNNER.format(hidden=HIDDEN), json.dumps(argvs), then],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    return report["results"], report["leaked"], report["extra"]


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
    predict = ["predict", str(image), *seg, "--segmenter-checkpoint", str(ckpt / "seg"),
               "--prompt-checkpoint", str(ckpt / "prompt")]  # fmt: skip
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
        "predict": [*predict, "--out", str(tmp_path / "pred")],
        "export": ["export", "--prompt-checkpoint", str(ckpt / "prompt"), "--example-size",
                   "64x64", "--out", str(tmp_path / "graph.onnx")],
        "bench": ["bench", "--models", "geomprompt", "--fast-paths", "openvino_int8", "--runs",
                  "1", "--warmup", "0", "--size", "64x64", "--out", str(tmp_path / "b.json")],
        "eval da2": [*evaluate, "--depth-source", "da2", "--out", str(tmp_path / "da2.json")],
        "report": ["report", str(tmp_path / "gt.json"), "--out", str(tmp_path / "report")],
        "predict ort": [*predict, "--backend", "onnxruntime", "--out", str(tmp_path / "p_ort")],
        "predict ov": [*predict, "--backend", "openvino", "--out", str(tmp_path / "p_ov")],
        "predict rerun": [*predict[:1], str(tmp_path / "run.bag"), *predict[2:], "--rerun",
                          str(tmp_path / "r.rrd"), "--out", str(tmp_path / "r.mcap")],
        "sweep": ["sweep", "--data", str(data), *seg, "--segmenter-checkpoint", str(ckpt / "seg"),
                  "--recovery-checkpoint", str(ckpt / "rec"), "--corruptions", "hole",
                  "--severities", "0.5", "--max-images", "1", "--protocol", "single",
                  "--no-progress", "--out", str(tmp_path / "sweep"), *common],
    }  # fmt: skip
    results, leaked, extra = _run_hidden(list(runs.values()), tmp_path, _BENCH_AND_GPU_CHECK)
    got = dict(zip(runs, results))
    assert leaked == [], f"hidden packages were imported anyway: {leaked}"
    for name in ("help", "train-segmenter", "train", "eval gt", "eval zeros", "eval geomprompt"):
        assert got[name]["rc"] == 0, (name, got[name]["err"][-2000:])
    assert got["predict"]["rc"] == 0, got["predict"]["err"][-2000:]
    assert "COMMAND" in got["help"]["out"]
    assert (tmp_path / "gp_run" / "best").is_dir() and (tmp_path / "gt.json").is_file()
    train_notes = got["train"]["err"] + got["train"]["out"]
    assert "tensorboard" in train_notes and "[train]" in train_notes
    for name, needs in (("export", "deploy"), ("bench", "deploy"), ("eval da2", "baselines"),
                        ("report", "reports"), ("predict ort", "deploy"), ("predict ov", "deploy"),
                        ("predict rerun", "rerun")):  # fmt: skip
        rc, err = got[name]["rc"], got[name]["err"]
        lines = [line for line in err.splitlines() if line.strip()]
        assert rc == 2, (name, err[-2000:])
        assert len(lines) == 1 and f"[{needs}]" in lines[0], (name, err[-2000:])
        assert f'pip install -e ".[{needs}]"' in lines[0], lines[0]
    # sabotage: predict's _check_extras not called: --backend failed in the ONNX export after
    # the models loaded (a traceback), --rerun after them; no output may be left either
    for left in ("p_ort", "p_ov", "r.mcap", "r.rrd"):
        assert not (tmp_path / left).exists(), left
    # sabotage: sweep drawing regardless (draw = cfg.figure): rc 2 after the work. The tables
    # come without the figure, and one line, the first, says so and names the extra
    err = got["sweep"]["err"]
    assert got["sweep"]["rc"] == 0, err[-2000:]
    assert "figures skipped" in err.splitlines()[0] and '".[reports]"' in err.splitlines()[0]
    assert (tmp_path / "sweep" / "sweep.csv").is_file()
    assert not (tmp_path / "sweep" / "robustness.png").exists()
    # sabotage: bench's row skip removed: run_bench raised at da2_vits. The row whose extra is
    # missing is skipped with one line naming it, the rest measured
    bench = extra["bench"]
    skipped = [line for line in bench["err"].splitlines() if "da2_vits" in line]
    assert len(skipped) == 1 and '".[baselines]"' in skipped[0], bench["err"]
    assert bench["err"].index("skipping da2_vits") < bench["err"].index("building geomprompt")
    assert bench["report"]["models"]["geomprompt"]["latency_ms"]["median"] > 0
    assert "da2_vits" in bench["report"]["skipped"] and "da2_vits" not in bench["report"]["models"]
    # sabotage: gpu_check's skip removed: da2 rows were errors (before: UnboundLocalError).
    # Depth Anything's rows are skipped (the extra named once each), the rest timed
    rows = {r["model"]: r for r in extra["gpu_check"]["rows"]}
    for key in ("da2_vits", "da2_vitb"):
        assert '".[baselines]"' in rows[key]["skipped"] and "error" not in rows[key], rows[key]
    for key in ("geomprompt", "geomprompt_recovery", "dformer_base", "geminifusion_mit_b3"):
        assert rows[key]["eager_ms"] > 0 and "error" not in rows[key], rows[key]


def test_bench_leaves_out_the_default_fast_paths_whose_packages_are_missing(monkeypatch):
    # sabotage: _installed_paths keeping every name: the onnxruntime / OpenVINO paths stayed
    from geomprompt.benchmark.bench import _installed_paths

    for name in ("onnx", "onnxruntime", "openvino", "nncf"):
        monkeypatch.setitem(sys.modules, name, None)
    said: list[str] = []
    names = ["eager_fp32", "channels_last", "onnxruntime", "openvino_int8"]
    assert _installed_paths(names, said.append) == ["eager_fp32", "channels_last"]
    assert len(said) == 2 and all('".[deploy]"' in line for line in said), said

"""The console script: subcommands exist, errors are one actionable line, not a traceback."""

import subprocess
import sys

import pytest

from geomprompt.checks import segmenter_of
from geomprompt.cli import build_parser, main
from geomprompt.config import config_from_mapping
from geomprompt.evaluation.config import EvalConfig
from geomprompt.predict.config import PredictConfig
from geomprompt.training.config import PromptTrainConfig


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "geomprompt", *args], capture_output=True, text=True, timeout=120
    )


def test_models_lists_every_family():
    r = _run("models")
    assert r.returncode == 0, r.stderr
    names = r.stdout.split()
    assert "dformer_base" in names and "geminifusion_mit_b3" in names
    assert "geomprompt_vits16" in names and "geomprompt_recovery_vits16" in names


def test_every_subcommand_is_registered():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    expected = {
        "alternatives",
        "models",
        "synth",
        "train",
        "train-segmenter",
        "eval",
        "sweep",
        "report",
        "bench",
        "predict",
        "export",
        "demo",
        "app",
    }
    assert expected <= set(sub.choices)


def test_user_error_is_one_line_without_traceback(tmp_path, capsys):
    code = main(
        [
            "train-segmenter",
            "--data",
            str(tmp_path / "missing"),
            "--out",
            str(tmp_path / "run"),
            "--segmenter",
            "dformer_tiny",
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err and "missing" in err


def test_required_flag_message(tmp_path, capsys):
    assert main(["train", "--out", str(tmp_path / "r")]) == 2
    assert "--data is required" in capsys.readouterr().err


def test_segmenter_is_read_from_the_checkpoint_and_a_contradiction_refused(tmp_path, capsys):
    # sabotage: checks.segmenter_of returning at once: predict without --segmenter failed at
    # the pipeline, eval and train refused "--segmenter is required"-like, the contradiction
    # loaded anyway; segmenter_name without the contradiction test passed the wrong name on
    import json

    from helpers import write_tiny_checkpoints, write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "data", 2, 1, size=(32, 32))
    ck = write_tiny_checkpoints(tmp_path / "ck")
    image = str(data / "RGB" / "0000.jpg")
    seg, gp = (
        ["--segmenter-checkpoint", str(ck / "seg")],
        ["--prompt-checkpoint", str(ck / "prompt")],
    )
    out = tmp_path / "pred"
    assert main(["predict", image, *seg, *gp, "--device", "cpu", "--out", str(out)]) == 0
    assert json.loads((out / "predictions.json").read_text())["outputs"]
    assert "segmenter: dformer_tiny" in (out / "config.yaml").read_text()
    official = tmp_path / "SUNRGBD_DFormer_Tiny.pth"  # records no model: the prompt's record
    official.write_bytes(b"")
    given = {"inputs": [image], "segmenter_checkpoint": str(official), "out": "o"}
    cfg = config_from_mapping({**given, "prompt_checkpoint": str(ck / "prompt")}, PredictConfig)
    segmenter_of(cfg)
    assert cfg.segmenter == "dformer_tiny"
    for cls, more in ((EvalConfig, {"depth_source": "gt"}), (PromptTrainConfig, {})):
        given = {"data": str(data), "segmenter_checkpoint": str(ck / "seg"), "out": "o", **more}
        cfg = config_from_mapping(given, cls)
        segmenter_of(cfg)
        assert cfg.segmenter == "dformer_tiny"
        with pytest.raises(ValueError, match="name the segmenter"):
            segmenter_of(config_from_mapping({**given, "segmenter_checkpoint": str(official)}, cls))
    capsys.readouterr()
    wrong = ["--segmenter", "geminifusion_mit_b0", *seg]
    runs = [["predict", image, *wrong, *gp, "--out", str(tmp_path / "p2")],
            ["eval", "--data", str(data), *wrong, "--depth-source", "gt", "--out", str(tmp_path / "e.json")],
            ["train", "--data", str(data), *wrong, "--out", str(tmp_path / "t")]]  # fmt: skip
    for argv in runs:
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "--segmenter geminifusion_mit_b0, but" in err and "holds a dformer_tiny" in err, err
    assert not any((tmp_path / name).exists() for name in ("p2", "e.json", "t"))

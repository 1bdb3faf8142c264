"""The console script: subcommands exist, errors are one actionable line, not a traceback."""

import subprocess
import sys

from geomprompt.cli import build_parser, main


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

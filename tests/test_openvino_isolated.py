"""Runs the OpenVINO tests (tests/openvino/) in a pytest process of their own.

OpenVINO and NNCF share native thread pools and libraries with PyTorch; in the main process,
after the rest of the suite, they crashed the interpreter at the next test (SIGSEGV). A separate
process keeps each test honest (it fails here with the inner run's output) without that.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import OPENVINO_RUN

pytest.importorskip("openvino")

HERE = Path(__file__).parent


def test_openvino_tests_pass_in_their_own_process():
    env = {**os.environ, OPENVINO_RUN: "1"}
    cmd = [sys.executable, "-m", "pytest", str(HERE / "openvino"), "-p", "no:cacheprovider"]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=HERE.parent)
    tail = (run.stdout + run.stderr)[-6000:]
    assert run.returncode == 0, f"tests/openvino failed (exit {run.returncode}):\n{tail}"
    assert " passed" in tail and " failed" not in tail, tail

"""Shared test settings: small thread counts keep the suite steady on a 2-core machine."""

import os

import pytest
import torch

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
torch.set_num_threads(1)  # small ops: threads only add contention on 2 cores


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


#: OpenVINO (with NNCF) and PyTorch share native thread pools and libraries; in one process after
#: the rest of the suite they crashed the interpreter (SIGSEGV) at the next test. The OpenVINO
#: tests therefore run in their own pytest process (tests/test_openvino_isolated.py), which sets
#: this variable; the main run does not collect them itself.
OPENVINO_RUN = "GEOMPROMPT_OPENVINO_TESTS"
collect_ignore = [] if os.environ.get(OPENVINO_RUN) else ["openvino"]


#: What ``geomprompt.evaluation.routed.latency.health_latency`` returns in demo tests that do not
#: check the latency (the real one times the paper's ViT-S/16 at 480x640, ~15 s a call here):
#: :func:`fake_health_latency` and :data:`FAKE_LATENCY_CODE`.
FAKE_LATENCY = {"size": [480, 640], "health_ms": {"stats": 1.0}, "estimator": "stats",
                "health_check_ms": 1.0, "geomprompt_ms": 100.0, "ratio": 0.01, "threads": 1,
                "prompt_model": "stand-in (latency not measured in this test)", "device": "cpu"}  # fmt: skip
#: Python that installs the stand-in (a ``python -c`` prefix, or a ``sitecustomize``).
FAKE_LATENCY_CODE = (
    "import geomprompt.evaluation.routed.latency as _latency\n"
    f"_latency.health_latency = lambda *args, **kwargs: dict({FAKE_LATENCY!r})\n"
)


@pytest.fixture
def fake_health_latency(tmp_path_factory, monkeypatch):
    """The stand-in latency in this process and in every Python process it starts (worker
    processes of the demo's jobs), through a ``sitecustomize`` on ``PYTHONPATH``."""
    import geomprompt.evaluation.routed.latency as latency

    hook = tmp_path_factory.mktemp("fake_latency")
    (hook / "sitecustomize.py").write_text(FAKE_LATENCY_CODE)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(hook), os.environ.get("PYTHONPATH", "")]))
    monkeypatch.setattr(latency, "health_latency", lambda *a, **k: dict(FAKE_LATENCY))
    return FAKE_LATENCY

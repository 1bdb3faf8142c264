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

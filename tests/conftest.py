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

"""``geomprompt train-segmenter`` on two ``gloo`` processes equals one process.

The same effective batch either way: one process with accumulation 2 (batch 2, effective 4)
against ``torchrun --nproc_per_node=2`` with accumulation 1. As in the two-process test of
``geomprompt train`` (``tests/test_training.py``), the sampler gives micro-step ``m`` of
process ``rank`` the chunk ``m * world + rank`` and seeds each micro-batch the same way in both
layouts, so the gradients of every optimizer step are the same sums.

What is compared: the final trainable parameters (and their EMA, and AdamW's moments) within
1e-6 relative. What is not: BatchNorm's running statistics. The segmenter is trained, so its
BatchNorm layers are in training mode, where they normalise with each micro-batch's own
statistics (the same micro-batches in both layouts, so the same parameters) and update their
running statistics as a side effect: one process updates them on both micro-batches of a step,
while under DDP each rank updates its own and rank 0's are broadcast and saved. They differ
legitimately (``docs/recipe.md``), and the test checks that they do, so that what is left out
stays what the documentation says.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from geomprompt.models import create_model
from helpers import write_tiny_dataset

BN_STATS = ("running_mean", "running_var", "num_batches_tracked")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data"), n_train=10, n_test=2)


def one_and_two_processes(command: list[str], tmp_path: Path, port: int) -> tuple[Path, Path]:
    """Run ``geomprompt COMMAND`` in one process (in the background) and under ``torchrun`` on
    two; returns their run folders ``(one, two)``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    one = subprocess.Popen(
        [sys.executable, "-m", "geomprompt", *command, "--out", str(tmp_path / "one")],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    two = subprocess.run(
        [
            sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
            "--master_port", str(port), "-m", "geomprompt", *command,
            "--out", str(tmp_path / "two"),
        ],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )  # fmt: skip
    _, err = one.communicate(timeout=300)
    assert one.returncode == 0, err[-3000:]
    assert two.returncode == 0, two.stderr[-3000:]
    return tmp_path / "one", tmp_path / "two"


@pytest.mark.slow
@pytest.mark.skipif(not torch.distributed.is_available(), reason="no torch.distributed")
def test_train_segmenter_on_two_processes_matches_one(data, tmp_path):
    command = [
        "train-segmenter", "--data", str(data), "--segmenter", "dformer_tiny",
        "--decoder-channels", "32", "--epochs", "2", "--batch-size", "2",
        "--effective-batch", "4", "--crop", "64x64", "--scales", "0.75,1.0", "--workers", "0",
        "--warmup-epochs", "1", "--val-fraction", "0.2", "--lr", "1e-3", "--ema",
        "--ema-rate", "0.1", "--device", "cpu",
        # A clip that triggers rescales every gradient to the same norm, which would hide a
        # wrong gradient scale (DDP or accumulation averaging) from the optimizer state too.
        "--grad-clip", "1000",
    ]  # fmt: skip
    one, two = one_and_two_processes(command, tmp_path, port=29531)
    h1 = json.loads((one / "summary.json").read_text())["history"]
    h2 = json.loads((two / "summary.json").read_text())["history"]
    l1 = [h["loss"] for h in h1 if "loss" in h]
    l2 = [h["loss"] for h in h2 if "loss" in h]
    assert len(l1) == len(l2) == 4  # 8 training images / 4 per step x 2 epochs
    assert l1 == pytest.approx(l2, rel=1e-4, abs=1e-5)

    model = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    parameters = {name for name, _ in model.named_parameters()}
    for name in ("model.safetensors", "ema.safetensors"):
        a = load_file(str(one / "last" / name))
        b = load_file(str(two / "last" / name))
        assert a.keys() == b.keys() and parameters <= a.keys(), name
        for key in sorted(parameters):
            torch.testing.assert_close(b[key], a[key], rtol=1e-6, atol=1e-12, msg=f"{name} {key}")
        for key in (k for k in a.keys() - parameters if not k.endswith(BN_STATS)):
            assert torch.equal(b[key], a[key]), f"{name}: buffer {key} differs"  # fixed buffers
    a = load_file(str(one / "last" / "model.safetensors"))
    b = load_file(str(two / "last" / "model.safetensors"))
    means = [k for k in a if k.endswith("running_mean")]
    assert means and any(not torch.equal(a[k], b[k]) for k in means), (
        "BatchNorm running statistics are equal across world sizes: update this test and "
        "docs/recipe.md, which say they differ"
    )
    s1 = torch.load(one / "last" / "trainer_state.pt", weights_only=True)
    s2 = torch.load(two / "last" / "trainer_state.pt", weights_only=True)
    assert s1["step"] == s2["step"] == 4
    assert s1["optimizer"]["param_groups"] == s2["optimizer"]["param_groups"]
    for i, entry in s1["optimizer"]["state"].items():
        for key, value in entry.items():
            torch.testing.assert_close(
                s2["optimizer"]["state"][i][key], value, rtol=1e-6, atol=1e-12, msg=f"{i}.{key}"
            )

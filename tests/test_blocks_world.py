"""The second, independent scene generator (examples/blocks_world.py) writes a loadable dataset."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from geomprompt.data import RGBDDataset

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "blocks_world.py"


def test_blocks_world_writes_the_sun_layout(tmp_path):
    out = tmp_path / "blocks"
    cmd = [sys.executable, str(SCRIPT), str(out), "--train", "6", "--test", "2", "--size", "48x64"]
    subprocess.run(cmd, check=True, capture_output=True)
    train, test = RGBDDataset(out, "train"), RGBDDataset(out, "test")
    assert len(train) == 6 and len(test) == 2
    assert tuple(train.classes) == ("floor", "wall", "box", "pillar", "ball")
    labels = []
    for i in range(len(train)):
        sample = train[i]
        assert sample["rgb"].shape[:2] == (48, 64) and sample["depth_u8"].shape == (48, 64)
        assert (
            sample["depth_u8"].min() == 0 and sample["depth_u8"].max() == 255
        )  # per-image min-max
        labels.append(np.unique(sample["label"]))
    seen = set(np.concatenate(labels).tolist())
    assert {0, 1} <= seen and len(seen - {255}) >= 3  # floor, wall and objects (0-based)
    again = tmp_path / "again"
    subprocess.run([*cmd[:2], str(again), *cmd[3:]], check=True, capture_output=True)
    for name in ("RGB/train_000003.jpg", "Depth/train_000003.png", "labels/train_000003.png"):
        assert (out / name).read_bytes() == (again / name).read_bytes()  # seeded

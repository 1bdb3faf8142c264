"""``train-segmenter --modality-dropout P``: which images train without depth, and that a resumed
run and ``P = 0`` train exactly what they should.

One tiny DFormer run at ``P = 0.5`` (:func:`spied`) records the depth the segmenter sees for
every training image of every epoch; it is the reference that a killed-and-resumed run must
equal bit for bit. A plain run (the training view without any dropout code) is the reference for
``P = 0``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from geomprompt.cli import main
from geomprompt.training import tasks
from geomprompt.training.cli import train_segmenter
from geomprompt.training.config import SegmenterTrainConfig
from geomprompt.training.loop import fit
from geomprompt.training.tasks import SegmenterTask, TrainView, depth_dropped
from helpers import write_tiny_dataset
from test_resume import HOOKS, Run

# 8 train images (2 of 10 carved out for validation), batch 2, effective batch 4:
# two optimizer steps per epoch, four in the run.
ARGS = [
    "--segmenter", "dformer_tiny", "--decoder-channels", "32", "--epochs", "2",
    "--batch-size", "2", "--effective-batch", "4", "--crop", "32x48", "--scales", "1.0",
    "--warmup-epochs", "0", "--workers", "0", "--lr", "1e-3", "--val-fraction", "0.2",
    "--checkpoint-every", "1", "--device", "cpu",
]  # fmt: skip


def _cfg(data: Path, out: Path, **kw) -> SegmenterTrainConfig:
    base = dict(
        data=str(data),
        out=str(out),
        segmenter="dformer_tiny",
        decoder_channels=32,
        epochs=2,
        batch_size=2,
        effective_batch=4,
        crop="32x48",
        scales=[1.0],
        warmup_epochs=0,
        workers=0,
        lr=1e-3,
        val_fraction=0.2,
        checkpoint_every=1,
        device="cpu",
        modality_dropout=0.5,
    )
    base.update(kw)
    return SegmenterTrainConfig(**base)


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(str(run / "last" / "model.safetensors"))


def _differing(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> list[str]:
    """The tensors of ``a`` and ``b`` that are not bit-equal (a missing key counts)."""
    return sorted(
        k for k in a.keys() | b.keys() if k not in a or k not in b or not torch.equal(a[k], b[k])
    )


class SpyTask(SegmenterTask):
    """A segmenter task that records, per micro-batch, ``(epoch, image index, depth seen)``."""

    def __init__(self) -> None:
        self.seen: list[tuple[int, int, torch.Tensor, torch.Tensor]] = []
        self.val_depth_max: list[float] = []

    def on_epoch(self, epoch, cfg, modules):
        self.epoch = epoch
        super().on_epoch(epoch, cfg, modules)

    def loss(self, net, batch, device, cfg):
        def spy(rgb, depth, **kw):
            for k, index in enumerate(batch["index"].tolist()):
                self.seen.append((self.epoch, index, depth[k].clone(), batch["depth_u8"][k]))
            return net(rgb, depth=depth, **kw)

        return super().loss(spy, batch, device, cfg)

    def predict(self, model, rgb, depth, index):
        self.val_depth_max.append(float(depth.max()))
        return super().predict(model, rgb, depth, index)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data"), n_train=10, n_test=1, size=(32, 48))


@pytest.fixture(scope="module")
def hooks(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("hooks")
    (folder / "sitecustomize.py").write_text(HOOKS)
    return folder


@pytest.fixture(scope="module")
def spied(data, tmp_path_factory) -> tuple[SpyTask, Path]:
    """The uninterrupted ``P = 0.5`` run, with what its segmenter saw."""
    task, run = SpyTask(), tmp_path_factory.mktemp("spied") / "run"
    fit(task, _cfg(data, run))
    return task, run


def test_the_draws_follow_the_seed_and_the_share():
    pairs = [(e, i) for e in range(4) for i in range(200)]

    def dropped(seed: int, share: float = 0.5) -> set[tuple[int, int]]:
        return {(e, i) for e, i in pairs if depth_dropped(seed, e, i, share)}

    assert dropped(0) == dropped(0)  # a pure function of (seed, epoch, index)
    assert dropped(0) != dropped(1)
    assert len(dropped(0) ^ dropped(1)) > 300  # independent, not a shifted copy
    by_epoch = [{i for e, i in dropped(0) if e == epoch} for epoch in range(4)]
    assert by_epoch[0] != by_epoch[1]  # drawn anew every epoch
    for share in (0.1, 0.3, 0.5, 0.9):
        got = np.mean([depth_dropped(7, e, i, share) for e in range(10) for i in range(1000)])
        assert abs(got - share) < 0.02, (share, got)
    assert not dropped(0, 0.0) and dropped(0, 1.0) == set(pairs)


def test_the_training_zeroes_exactly_the_drawn_images(spied):
    task, _ = spied
    assert len(task.seen) == 2 * 8  # every training image of both epochs, once
    zeroed = {(e, i) for e, i, d, _ in task.seen if not d.any()}
    drawn = {(e, i) for e, i, _, _ in task.seen if depth_dropped(0, e, i, 0.5)}
    assert zeroed == drawn
    assert 0 < len(drawn) < len(task.seen)  # both kinds are in this run
    for e, i, depth, depth_u8 in task.seen:
        if (e, i) in drawn:
            assert not depth_u8.any()  # the missing-depth input: zeros on the 8-bit scale too
        else:
            assert torch.equal(depth[0], depth_u8.float())  # the sensor depth, untouched
    assert task.val_depth_max and min(task.val_depth_max) > 0  # validation keeps the depth


def test_the_draws_survive_a_kill_and_resume(data, spied, hooks, tmp_path):
    _, ref = spied
    run = tmp_path / "run"
    args = ["train-segmenter", "--data", str(data), *ARGS, "--modality-dropout", "0.5"]
    first = Run(args, run, hooks, "first", pause_at=2)  # SIGKILLed after step 2 of 4
    try:
        first.kill_when_held()
    finally:
        first.close()
    cfg = _cfg(data, run)
    other = dataclasses.replace(cfg, modality_dropout=0.25)
    with pytest.raises(ValueError, match="--modality-dropout 0.5 there, 0.25 now"):
        train_segmenter(other, resume=True)
    summary = train_segmenter(cfg, resume=True)  # from last/ of step 1, mid-epoch 0
    assert (summary["start_step"], summary["steps"]) == (1, 4)
    assert not _differing(_weights(run), _weights(ref))
    meta = json.loads((ref / "best" / "config.json").read_text())
    assert meta["modality_dropout"] == 0.5


def test_zero_trains_the_plain_segmenter_bit_for_bit(data, spied, tmp_path, monkeypatch, capsys):
    assert main(["train-segmenter", "--data", str(data), *ARGS, "--modality-dropout", "0",
                 "--out", str(tmp_path / "zero")]) == 0  # fmt: skip
    assert "modality_dropout: 0.0" in (tmp_path / "zero" / "config.yaml").read_text()

    class PlainView(TrainView):  # the training samples without any dropout code
        def __getitem__(self, i):
            return self.transform(self.base[i], np.random.default_rng([self.seed, self.epoch, i]))

    monkeypatch.setattr(tasks, "TrainView", PlainView)
    assert main(["train-segmenter", "--data", str(data), *ARGS,
                 "--out", str(tmp_path / "plain")]) == 0  # fmt: skip
    plain = _weights(tmp_path / "plain")
    assert not _differing(_weights(tmp_path / "zero"), plain)
    assert _differing(_weights(spied[1]), plain)  # while P = 0.5 trains another model


@pytest.mark.parametrize("value", ["-0.1", "1.5", "nan"])
def test_a_share_outside_zero_to_one_is_one_line(data, tmp_path, capsys, value):
    argv = ["train-segmenter", "--data", str(data), *ARGS, "--out", str(tmp_path / "run")]
    assert main([*argv, "--modality-dropout", value]) == 2
    err = capsys.readouterr().err
    line = err.splitlines()[0]
    assert line.startswith(f"geomprompt train-segmenter: error: --modality-dropout {value}: ")
    assert "expected" in line and "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_dropout_with_an_rgb_only_model_is_refused(data, tmp_path, capsys):
    argv = ["train-segmenter", "--data", str(data), *ARGS, "--out", str(tmp_path / "run")]
    assert main([*argv, "--modality-dropout", "0.3", "--depth-input", "zeros"]) == 2
    assert "--depth-input zeros already replaces" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_init_checkpoint_fine_tunes_from_the_given_weights(data, spied, tmp_path, capsys):
    _, start = spied
    run = tmp_path / "tuned"
    # a learning rate too small to move the weights: the run ends where it started
    cfg = dataclasses.replace(
        _cfg(data, run), init_checkpoint=str(start), decoder_channels=0, lr=1e-12,
        modality_dropout=0.0, epochs=1,
    )  # fmt: skip
    train_segmenter(cfg)
    tuned, begun = _weights(run), _weights(start)
    assert tuned.keys() == begun.keys()
    learned = [k for k in tuned if "running_" not in k and "num_batches" not in k]  # not BN stats
    far = [k for k in learned if not torch.allclose(tuned[k], begun[k], atol=1e-5)]
    assert not far, far[:5]
    meta = json.loads((run / "best" / "config.json").read_text())
    assert meta["init_checkpoint"] == str(start)
    # from scratch, the same run ends elsewhere
    scratch = tmp_path / "scratch"
    train_segmenter(
        dataclasses.replace(cfg, init_checkpoint=None, decoder_channels=32, out=str(scratch))
    )
    assert set(_differing(_weights(scratch), begun)) & set(learned)
    # the architecture comes from the checkpoint; a missing file is one line
    argv = ["train-segmenter", "--data", str(data), *ARGS, "--out", str(tmp_path / "bad")]
    assert main([*argv, "--init-checkpoint", str(start)]) == 2
    assert "gives the architecture; drop --decoder-channels" in capsys.readouterr().err
    argv = [a for a in argv if a not in ("--decoder-channels", "32")]
    assert main([*argv, "--init-checkpoint", str(tmp_path / "nothing")]) == 2
    assert f"--init-checkpoint {tmp_path / 'nothing'} does not exist" in capsys.readouterr().err


class _Columns:
    """``n`` 8x12 samples whose label, colour and depth hold the column number (depth > 0)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, i: int) -> dict:
        cols = np.tile(np.arange(12, dtype=np.uint8), (8, 1))
        rgb = np.stack([cols * 10] * 3, -1)
        return {"rgb": rgb, "depth_u8": cols * 10 + 10, "label": cols.astype(np.int64),
                "index": i, "name": str(i)}  # fmt: skip


def test_which_images_lose_their_depth_is_drawn_apart_from_the_flip():
    # the dropout draw has its own stream: whether an image is flipped says nothing about
    # whether it loses its depth (one shared stream made the two the same on every image)
    from geomprompt.data.transforms import TrainTransform

    view = TrainView(_Columns(64), TrainTransform(crop=(8, 12), scales=(1.0,)), seed=5, epoch=1,
                     depth_dropout=0.5)  # fmt: skip
    items = [view[i] for i in range(64)]
    flipped = np.array([int(it["label"][0, 0]) == 11 for it in items])
    dropped = np.array([bool((it["depth"] == 0).all()) for it in items])
    assert 16 <= flipped.sum() <= 48 and 16 <= dropped.sum() <= 48
    assert 0.25 <= float((flipped == dropped).mean()) <= 0.75

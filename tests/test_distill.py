"""Distillation from the frozen segmenter with real depth (``--distill-weight``)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.models.segmenter import FrozenSegmenter
from geomprompt.training.config import PromptTrainConfig
from geomprompt.training.loop import TrainingError, fit
from geomprompt.training.losses import distill_loss, prompt_loss
from geomprompt.training.tasks import PromptTask
from helpers import write_tiny_dataset
from test_training import _cfg


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data"), n_train=10, n_test=2)


@pytest.fixture(scope="module")
def seg_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    return save_pretrained(model, tmp_path_factory.mktemp("seg") / "ckpt")


def test_distill_loss_hand_value():
    # Two classes, 1x3 pixels; the middle pixel is ignored (255).
    student = torch.tensor([[[[0.0, 5.0, 1.0]], [[0.0, -5.0, 0.0]]]])
    teacher = torch.tensor([[[[2.0, 0.0, 0.0]], [[0.0, 9.0, 0.0]]]])
    labels = torch.tensor([[[0, 255, 1]]])

    def kl(q: list[float], p: list[float]) -> float:
        return sum(a * (math.log(a) - math.log(b)) for a, b in zip(q, p))

    def softmax(x: list[float]) -> list[float]:
        e = [math.exp(v) for v in x]
        return [v / sum(e) for v in e]

    for t in (1.0, 2.0):
        pix0 = kl(softmax([2 / t, 0]), softmax([0, 0]))
        pix2 = kl(softmax([0, 0]), softmax([1 / t, 0]))
        want = t * t * (pix0 + pix2) / 2
        got = distill_loss(student, teacher, labels, temperature=t)
        assert got.item() == pytest.approx(want, rel=1e-6)
    assert distill_loss(teacher, teacher, labels).item() == pytest.approx(0.0, abs=1e-7)
    none = distill_loss(student.requires_grad_(), teacher, torch.full_like(labels, 255))
    assert none.item() == 0.0 and none.requires_grad


def _one_step(task: PromptTask, cfg: PromptTrainConfig) -> dict[str, float]:
    """Train ``cfg`` for one optimizer step (two micro-batches); the scalars it logged."""
    with pytest.raises(TrainingError, match="stopped after 1"):
        fit(task, cfg, stop_after_steps=1)
    return torch.load(Path(cfg.out) / "last" / "trainer_state.pt", weights_only=False)["history"][0]


class _PaperTask(PromptTask):
    """The paper's objective written out: prompt, segmenter, :func:`prompt_loss`, nothing else."""

    def loss(self, net, batch, device, cfg):
        rgb, label = batch["rgb"].to(device), batch["label"].to(device)
        prompt, delta, raw = net(rgb)
        logits = self.segmenter(rgb, prompt=prompt)
        total, parts = prompt_loss(
            logits.float(), label, raw.float(), delta.float(), cfg.tv_weight, cfg.l1_weight
        )
        return total, {"loss": total.detach()}


def _teacher_passes(monkeypatch) -> dict[str, int]:
    """Counts the segmenter's forwards given real depth (the teacher pass) from now on."""
    calls = {"depth": 0}
    real = FrozenSegmenter.forward

    def counted(self, rgb, depth=None, prompt=None, **kw):
        calls["depth"] += depth is not None
        return real(self, rgb, depth=depth, prompt=prompt, **kw)

    monkeypatch.setattr(FrozenSegmenter, "forward", counted)
    return calls


def test_distill_weight_zero_is_the_papers_loss_and_runs_no_teacher(
    data, seg_ckpt, tmp_path, monkeypatch
):
    kw = dict(epochs=1, ema=False)
    _one_step(_PaperTask(), _cfg(data, tmp_path / "paper", seg_ckpt, **kw))
    calls = _teacher_passes(monkeypatch)
    cfg = _cfg(data, tmp_path / "zero", seg_ckpt, distill_temperature=3.0, **kw)
    logged = _one_step(PromptTask(), cfg)
    assert calls["depth"] == 0, "weight 0 must not run the teacher"
    assert "distill" not in logged
    a = load_file(str(tmp_path / "paper" / "last" / "model.safetensors"))
    b = load_file(str(tmp_path / "zero" / "last" / "model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    calls["depth"] = 0
    on = _cfg(data, tmp_path / "on", seg_ckpt, distill_weight=5.0, distill_temperature=2.0, **kw)
    logged = _one_step(PromptTask(), on)
    assert calls["depth"] == 2  # one optimizer step of 2 micro-batches, one teacher pass each
    assert logged["distill"] > 0
    c = load_file(str(tmp_path / "on" / "last" / "model.safetensors"))
    assert any(not torch.equal(b[k], c[k]) for k in b), "distillation must change the weights"
    meta = (Path(on.out) / "last" / "config.json").read_text()
    assert '"distill_weight": 5.0' in meta and '"distill_temperature": 2.0' in meta
    assert "distill_weight: 5.0" in (Path(on.out) / "config.yaml").read_text()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("distill_weight", -0.5, "--distill-weight -0.5: expected a value >= 0"),
        ("distill_temperature", 0.0, "--distill-temperature 0.0: expected a positive"),
        ("distill_temperature", -1.0, "--distill-temperature -1.0: expected a positive"),
    ],
)
def test_bad_distill_settings_are_refused(data, seg_ckpt, tmp_path, field, value, message):
    cfg = _cfg(data, tmp_path / "x", seg_ckpt, **{field: value})
    assert isinstance(cfg, PromptTrainConfig)
    with pytest.raises(ValueError, match=message):
        cfg.check()

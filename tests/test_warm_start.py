"""The warm start of the prompt module's ViT (``pretrain-encoder``) and the demo's use of it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from geomprompt.demo import QUICK, SEGMENTERS, DemoPlan
from geomprompt.demo.plan import build_demo_plan
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.runtime import seed_everything
from geomprompt.training.cli import _check_encoder_weights
from geomprompt.training.tasks import PromptTask
from geomprompt.training.warm_start import WarmStartConfig, pretrain_encoder
from helpers import write_tiny_dataset

#: A demo plan at the tiny dataset's size, with the warm start on.
TINY_WARM = DemoPlan(
    n_train=8, n_test=2, size=(64, 64), seg_epochs=1, prompt_epochs=1, recovery_epochs=1,
    batch_size=4, precision="fp32", alternatives=False, warm_start_epochs=1,
)  # fmt: skip


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("data"), n_train=8, n_test=2)


@pytest.fixture(scope="module")
def seg_ckpt(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    model = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    return save_pretrained(model, tmp_path_factory.mktemp("seg") / "ckpt")


def test_every_prompt_module_of_the_demo_starts_from_the_one_warm_start(data, seg_ckpt, tmp_path):
    from geomprompt.demo.run import WARM_START_JOB, _jobs

    demo = build_demo_plan(TINY_WARM, tmp_path, data, device="cpu")
    warm = demo.warm_start
    trains = [r for r in demo.runs if r.kind == "train"]
    assert len(trains) == 2 * len(SEGMENTERS)  # GeomPrompt and Recovery on each segmenter
    assert {r.config.encoder_weights for r in trains} == {warm.out}
    jobs = {j.key: j for j in _jobs(demo, SEGMENTERS)}
    assert jobs[WARM_START_JOB].args == (warm,)
    assert all(WARM_START_JOB in j.needs for j in jobs.values() if j.args[0] == "train")

    made = pretrain_encoder(dataclasses.replace(warm, workers=0))
    assert len(made["losses"]) == 1
    state = load_file(warm.out)
    _check_encoder_weights(warm.out, warm.encoder, warm.image_size)  # what --encoder-weights reads
    seed_everything(warm.seed)
    fresh = create_model("geomprompt_vits16", encoder=warm.encoder, image_size=warm.image_size)
    assert any(not torch.equal(v, state[k]) for k, v in fresh.encoder.state_dict().items())

    dformer = next(r.config for r in trains if r.config.segmenter == "dformer_tiny")
    cfg = dataclasses.replace(dformer, segmenter_checkpoint=str(seg_ckpt))
    task = PromptTask()
    task.build(cfg, torch.device("cpu"), None)
    started = task.module.encoder.state_dict()
    assert started.keys() == state.keys()
    assert all(torch.equal(started[k], state[k]) for k in state), "not the warm-start weights"
    with pytest.raises(FileExistsError, match="--force"):
        pretrain_encoder(warm)


def test_warm_start_is_off_by_default(tmp_path):
    from geomprompt.demo.cli import DemoConfig

    assert QUICK.warm_start_epochs == 0 and DemoConfig().warm_start_epochs == 0
    demo = build_demo_plan(QUICK, tmp_path, "data")
    assert demo.warm_start is None
    assert all(r.config.encoder_weights == "" for r in demo.runs if r.kind == "train")
    with pytest.raises(ValueError, match="--out enc.pt: expected a .safetensors"):
        WarmStartConfig(data="d", out="enc.pt").check()

"""Wrong inputs to the Python API (and the checks the commands share with it) that passed
without a word: each is now a clear error, or a warning where the input is legitimate but
suspicious. Tiny models only; nothing is trained."""

from __future__ import annotations

import dataclasses
import shutil
import warnings

import numpy as np
import pytest
import torch

import geomprompt as gp
from geomprompt.cli import main
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from helpers import tiny_prompt, write_tiny_dataset


# ------------------------------------------------------------------------------ depth
def test_encode_depth_refuses_negated_and_colour_maps():
    metres = np.linspace(0.5, 4.0, 48 * 64, dtype=np.float32).reshape(48, 64)
    with pytest.raises(ValueError, match=r"only negative values \(-4\.\.-0\.5\)"):
        gp.encode_depth(-metres)
    with pytest.raises(ValueError, match=r"one \(H, W\) map of metres, got shape \(48, 64, 3\)"):
        gp.encode_depth(np.repeat(metres[..., None], 3, axis=2))
    assert gp.encode_depth(metres[..., None]).shape == (48, 64)  # one channel is fine
    partly = metres.copy()
    partly[:4] = -1.0  # a few negative pixels are holes, as documented
    assert (gp.encode_depth(partly)[:4] == 0).all() and gp.encode_depth(partly)[4:].any()


def test_pipeline_refuses_float_metres_on_the_8_bit_input():
    from geomprompt.models.segmenter import FrozenSegmenter
    from geomprompt.predict import Pipeline

    seg = FrozenSegmenter(create_model("dformer_tiny", num_classes=4, decoder_channels=32))
    pipe = Pipeline(seg, trust_depth=True, device="cpu")
    rgb = np.random.default_rng(0).integers(0, 255, (32, 32, 3), dtype=np.uint8)
    metres = np.linspace(0.4, 3.9, 32 * 32, dtype=np.float32).reshape(32, 32)
    with pytest.raises(ValueError, match=r"values 0\.4\.\.3\.9, which reads as metres") as err:
        pipe(rgb, metres)
    assert "pipe.encode_depth(metres)" in str(err.value)
    # the same scene encoded, and float depth on the 8-bit scale, are segmented
    assert pipe(rgb, pipe.encode_depth(metres)).labels.shape == (32, 32)
    assert pipe(rgb, pipe.encode_depth(metres).astype(np.float32)).labels.shape == (32, 32)


def test_create_model_refuses_no_classes():
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match=r"num_classes=.*expected a whole number of classes"):
            create_model("dformer_tiny", num_classes=bad)
    assert (
        create_model("dformer_tiny", num_classes=np.int64(3), decoder_channels=32).num_classes == 3
    )


# ------------------------------------------------------------------------------ routing
def test_missing_depth_never_goes_to_the_sensor_route():
    from geomprompt.routing.router import Router

    always = dataclasses.replace(Router.default(), fixed="sensor")  # fit-router's always-sensor
    good = np.tile(np.linspace(20, 230, 64, dtype=np.float32), (48, 1)).astype(np.uint8)
    assert always.decide(good, (48, 64)).route == "sensor"
    for missing in (None, np.zeros((48, 64), np.uint8)):
        assert always.decide(missing, (48, 64)).route == "geomprompt"
        always.reset()
        assert always.decide(good, (48, 64), sequence=True).route == "sensor"
        assert always.decide(missing, (48, 64), sequence=True).route != "sensor"
    # with only the segmenter loaded there is nothing else: the sensor route gets it
    assert always.decide(None, (48, 64), available=("sensor",)).route == "sensor"


def test_a_fitted_policy_never_sends_missing_depth_to_the_sensor():
    from geomprompt.routing.health import KINDS
    from geomprompt.routing.policy import fit_policy

    n = 6  # missing frames on which the sensor route happens to score best (random models)
    cms = np.zeros((n, 3, 2, 2))
    cms[:, 0] = np.eye(2) * 10  # sensor: right
    cms[:, 1:, 0, 1] = 10  # recovery, geomprompt: wrong
    kinds = np.full(n, KINDS.index("missing"))
    policy = fit_policy(kinds, np.ones(n), cms)
    assert policy.route("missing", 1.0)[0] != "sensor", policy.thresholds["missing"]


def test_validation_stream_of_one_condition_refused_and_gaps_warned(monkeypatch):
    from geomprompt import checks
    from geomprompt.evaluation.routed.fit import check_validation_stream
    from geomprompt.routing.stream import draw_conditions

    with pytest.raises(ValueError, match="has 1 frame"):
        check_validation_stream(draw_conditions(1), "val")
    checks.begin_command(None)  # library use: the warning is a Python warning
    with pytest.warns(UserWarning, match=r"\(val, 4 frames\) holds no missing depth"):
        check_validation_stream(draw_conditions(4), "val")  # scale_shift, banding, blur, clean
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_validation_stream(draw_conditions(6), "val")  # clean and missing among them


# ------------------------------------------------------------------- prompt vs segmenter
@pytest.fixture(scope="module")
def trained_pair(tmp_path_factory):
    """``seg/`` (a tiny DFormer) and ``prompt/`` recording its fingerprint, as train does."""
    from geomprompt.models.fingerprint import weights_fingerprint

    root = tmp_path_factory.mktemp("pair")
    torch.manual_seed(0)
    seg = save_pretrained(create_model("dformer_tiny", num_classes=4, decoder_channels=32),
                          root / "seg", task="segmenter")  # fmt: skip
    prompt = save_pretrained(
        tiny_prompt(), root / "prompt", method="geomprompt", segmenter="dformer_tiny",
        segmenter_checkpoint=str(seg), segmenter_weights=weights_fingerprint(seg),
    )  # fmt: skip
    return root, seg, prompt


def test_prompt_with_other_segmenter_weights_of_the_same_name_is_refused(
    trained_pair, tmp_path, capsys
):
    from geomprompt.predict import Pipeline

    root, seg, prompt = trained_pair
    moved = shutil.copytree(seg, tmp_path / "moved")  # the same weights elsewhere: accepted
    kw = {"segmenter": "dformer_tiny", "prompt_checkpoint": prompt, "device": "cpu"}
    assert Pipeline.from_checkpoints(segmenter_checkpoint=moved, **kw).prompt is not None
    other = tmp_path / "seg"  # other weights under the same name
    torch.manual_seed(1)
    save_pretrained(create_model("dformer_tiny", num_classes=4, decoder_channels=32), other,
                    task="segmenter")  # fmt: skip
    with pytest.raises(ValueError, match="holds other weights") as err:
        Pipeline.from_checkpoints(segmenter_checkpoint=other, **kw)
    assert f"was trained against the segmenter weights {seg}" in str(err.value)
    # a command refuses it before loading anything (eval loads the modules its own way)
    data = write_tiny_dataset(tmp_path / "d", n_train=1, n_test=1, size=(32, 32))
    argv = ["eval", "--data", str(data), "--segmenter", "dformer_tiny", "--segmenter-checkpoint",
            str(other), "--depth-source", "geomprompt", "--prompt-checkpoint", str(prompt),
            "--protocol", "single", "--workers", "0", "--out", str(tmp_path / "r.json")]  # fmt: skip
    assert main(argv) == 2
    line = capsys.readouterr().err.splitlines()[0]
    assert line.startswith(f"geomprompt eval: error: --prompt-checkpoint {prompt} was trained")
    assert not (tmp_path / "r.json").exists()


# ------------------------------------------------------------------------------ texts
def test_load_segmenter_on_a_missing_file_names_the_file():
    from geomprompt.models.io import CheckpointError

    with pytest.raises(CheckpointError, match="checkpoint /nowhere/seg.pth does not exist"):
        gp.load_segmenter(checkpoint="/nowhere/seg.pth")
    with pytest.raises(ValueError, match="the first argument is the segmenter's registered name"):
        gp.load_segmenter("/nowhere/seg.pth")


def test_pretrained_encoder_without_cached_weights_names_the_flags(
    trained_pair, tmp_path, capsys, monkeypatch
):
    import geomprompt.models.geomprompt as gpm

    monkeypatch.setattr(gpm, "_cached_timm_weights", lambda encoder: None)
    data = write_tiny_dataset(tmp_path / "d", n_train=2, n_test=1, size=(32, 32))
    argv = ["train", "--data", str(data), "--segmenter", "dformer_tiny",
            "--segmenter-checkpoint", str(trained_pair[1]), "--encoder", "vit_tiny_patch16_224",
            "--pretrained-encoder", "--out", str(tmp_path / "run")]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--pretrained-encoder: no local timm weights for --encoder vit_tiny_patch16_224" in err
    assert "--encoder-weights FILE" in err and "pretrained_file=" not in err, err


def test_app_demo_on_a_folder_that_is_no_demo(tmp_path):
    from geomprompt.app.models import demo_sources

    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="holds no demo") as err:
        demo_sources(tmp_path)
    assert f"demo --out {tmp_path}" not in str(err.value)  # that run would be refused
    (tmp_path / "jobs").mkdir()  # a demo that stopped: resuming it is the advice
    with pytest.raises(ValueError, match=f"run `geomprompt demo --out {tmp_path}` again"):
        demo_sources(tmp_path)

"""Every bad input a new user tried (issue 17) gives one clear line, before any long work.

The table runs the console script in this process (``geomprompt.cli.main``): each row is a
command line that must exit 2 with one ``geomprompt CMD: error: ...`` line holding the given
fragment, no traceback, and nothing written at the fresh output path ``{new}``. Warnings and
the cases that must go on (a run folder without a checkpoint, ``synth --force``, a graph that
fails verification) have their own tests below.
"""

from __future__ import annotations

import json
import re
import shlex
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from geomprompt import checks
from geomprompt.cli import main
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from helpers import write_tiny_dataset

TINY_VIT = "--encoder vit_tiny_patch16_224 --image-size 64"


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, str]:
    """Paths the table refers to as ``{name}``."""
    root = tmp_path_factory.mktemp("bad")
    paths: dict[str, Path] = {}
    paths["data"] = write_tiny_dataset(root / "data", n_train=4, n_test=2, size=(32, 48))
    torch.manual_seed(0)
    seg = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    paths["seg"] = save_pretrained(seg, root / "seg", task="segmenter")
    prompt = create_model("geomprompt_vits16", encoder="vit_tiny_patch16_224", image_size=64)
    paths["prompt"] = save_pretrained(
        prompt, root / "prompt", method="geomprompt", segmenter="dformer_tiny"
    )
    recovery = create_model(
        "geomprompt_recovery_vits16", encoder="vit_tiny_patch16_224", image_size=64
    )
    paths["recovery"] = save_pretrained(
        recovery, root / "recovery", method="recovery", segmenter="dformer_tiny"
    )
    paths["file"] = root / "a_file"
    paths["file"].write_text("not a folder")
    paths["folder"] = root / "a_folder"
    paths["folder"].mkdir()
    # a run that stopped before its first checkpoint, and one killed before its first validation
    paths["run_empty"] = root / "run_empty"
    paths["run_empty"].mkdir()
    (paths["run_empty"] / "config.yaml").write_text("epochs: 1\n")
    paths["run_killed"] = root / "run_killed"
    shutil.copytree(paths["seg"], paths["run_killed"] / "last")
    (paths["run_killed"] / "config.yaml").write_text("epochs: 1\n")
    # a checkpoint's weights without its config.json, and one cut short
    paths["loose"] = root / "loose" / "model.safetensors"
    paths["loose"].parent.mkdir()
    shutil.copy(paths["prompt"] / "model.safetensors", paths["loose"])
    paths["truncated"] = root / "truncated"
    paths["truncated"].mkdir()
    shutil.copy(paths["prompt"] / "config.json", paths["truncated"])
    weights = (paths["prompt"] / "model.safetensors").read_bytes()
    (paths["truncated"] / "model.safetensors").write_bytes(weights[: len(weights) // 3])
    # encoder weights that are no ViT state dict / no torch file at all
    paths["random_pth"] = root / "random.pth"
    torch.save({"a": torch.zeros(3)}, paths["random_pth"])
    paths["garbage_pth"] = root / "garbage.pth"
    paths["garbage_pth"].write_bytes(np.random.default_rng(0).bytes(1000))
    paths["module_pth"] = root / "module.pth"
    torch.save(torch.nn.Linear(2, 2), paths["module_pth"])  # a pickled model, not a state dict
    # images: an RGB photo, a colour picture given as depth, 16-bit depth in millimetres
    rng = np.random.default_rng(0)
    paths["image"] = root / "photo.png"
    Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)).save(paths["image"])
    paths["colour"] = root / "colour.png"
    Image.fromarray(rng.integers(0, 255, (32, 48, 3), dtype=np.uint8)).save(paths["colour"])
    paths["mm16"] = root / "depth_mm.png"
    Image.fromarray(np.linspace(0, 3825, 32 * 48).reshape(32, 48).astype(np.uint16)).save(
        paths["mm16"]
    )
    # results: one real, one unrelated JSON, one broken JSON
    from geomprompt.evaluation.evaluate import evaluate, write_result

    result = evaluate(
        str(paths["data"]), "dformer_tiny", str(paths["seg"]), protocol="single",
        device="cpu", progress=False,
    )  # fmt: skip
    paths["result"] = write_result(root / "results" / "gt.json", result)
    paths["unrelated"] = root / "unrelated.json"
    paths["unrelated"].write_text(json.dumps({"steps": 3, "history": []}))
    paths["broken_json"] = root / "broken.json"
    paths["broken_json"].write_text("{not json")
    # an existing dataset and an existing graph
    paths["dataset"] = root / "old_dataset"
    (paths["dataset"] / "RGB").mkdir(parents=True)
    (paths["dataset"] / "train.txt").write_text("RGB/x.jpg\n")
    paths["onnx"] = root / "existing.onnx"
    paths["onnx"].write_bytes(b"an earlier graph")
    return {k: str(v) for k, v in paths.items()}


TRAIN = "train --data {data} --segmenter dformer_tiny --segmenter-checkpoint {seg} " + TINY_VIT
TRAIN += " --crop 32x32 --workers 0 --out {new}"
SEGTRAIN = "train-segmenter --data {data} --segmenter dformer_tiny --crop 32x32 --workers 0"
EVAL = "eval --data {data} --segmenter dformer_tiny --segmenter-checkpoint {seg} --protocol single"
EVAL += " --no-progress --workers 0"
SWEEP = "sweep --data {data} --segmenter dformer_tiny --segmenter-checkpoint {seg} --sources broken"
BENCH = "bench --models geomprompt --runs 1 --warmup 0 --size 64x64 --no-compile"
EXPORT = "export --prompt-checkpoint {prompt} --example-size 64x64"
PREDICT = "predict {image} --segmenter dformer_tiny --segmenter-checkpoint {seg} --out {new}"

CASES = [
    # synth
    ("synth-out-file", "synth --out {file} --train 1 --test 1 --size 32x32", "--out {file} is a file"),
    ("synth-existing", "synth --out {dataset} --train 1 --test 1 --size 32x32", "pass --force to replace it"),
    ("synth-size", "synth --out {new} --train 1 --test 1 --size 8x8", "--size 8x8: expected at least 16x16"),
    # train-segmenter / train: outputs and ranges
    ("seg-out-file", SEGTRAIN + " --out {file}", "--out {file} is a file; expected a folder"),
    ("batch-0", SEGTRAIN + " --out {new} --batch-size 0", "--batch-size 0: expected a value >= 1"),
    ("effective-0", SEGTRAIN + " --out {new} --effective-batch 0", "--effective-batch 0: expected"),
    ("epochs-0", SEGTRAIN + " --out {new} --epochs 0", "--epochs 0: expected a value >= 1"),
    ("epochs-neg", TRAIN + " --epochs -1", "--epochs -1: expected a value >= 1"),
    ("lr-neg", SEGTRAIN + " --out {new} --lr -1", "--lr -1.0: expected a positive value"),
    ("lr-encoder", TRAIN + " --lr-encoder -1", "--lr-encoder -1.0: expected a positive value"),
    ("lr-decoder", TRAIN + " --lr-decoder 0", "--lr-decoder 0.0: expected a positive value"),
    ("tv-weight", TRAIN + " --tv-weight -1", "--tv-weight -1.0: expected a value >= 0"),
    ("l1-weight", TRAIN + " --l1-weight -0.5", "--l1-weight -0.5: expected a value >= 0"),
    ("weight-decay", TRAIN + " --weight-decay -1", "--weight-decay -1.0: expected a value >= 0"),
    ("ema-rate", TRAIN + " --ema-rate 2", "--ema-rate 2.0: expected a value in (0, 1]"),
    ("val-fraction-0", TRAIN + " --val-fraction 0", "--val-fraction 0.0: expected a fraction in (0, 1)"),
    ("val-fraction-neg", SEGTRAIN + " --out {new} --val-fraction -0.2", "--val-fraction -0.2"),
    ("scales", TRAIN + " --scales 1,-1", "--scales 1.0,-1.0: expected a positive value"),
    ("crop-text", TRAIN + " --crop 48", "--crop: expected a size like 480x640 (HxW)"),
    ("severity-range", TRAIN + " --method recovery --severity-min 0.8 --severity-max 0.2", "--severity-min 0.8 is above"),
    ("drop-path", SEGTRAIN + " --out {new} --drop-path-rate 2", "--drop-path-rate 2.0: expected a rate in [0, 1)"),
    ("prior-weight-family", SEGTRAIN + " --out {new} --depth-prior-weight 10", "only DFormerv2 has a geometry prior"),
    ("prior-weight-0", SEGTRAIN + " --out {new} --depth-prior-weight 0", "--depth-prior-weight 0.0: expected a positive value"),
    # train: the encoder, its weights, the segmenter's run folder
    ("encoder-nonsense", TRAIN + " --encoder vit_nonsense", "--encoder vit_nonsense is not a timm ViT"),
    ("encoder-resnet", TRAIN + " --encoder resnet18", "--encoder resnet18 is not a timm ViT"),
    ("encoder-patch14", TRAIN + " --encoder vit_small_patch14_dinov2", "has another patch size than 16"),
    ("weights-random", TRAIN + " --encoder-weights {random_pth}", "is not a state dict of vit_tiny_patch16_224"),
    ("weights-garbage", TRAIN + " --encoder-weights {garbage_pth}", "cannot be read as a state dict"),
    ("weights-pickled", TRAIN + " --encoder-weights {module_pth}", "it pickles Python objects, e.g. a whole model"),
    ("weights-missing", TRAIN + " --encoder-weights {new}.pth", "does not exist; expected a timm state dict"),
    ("seg-run-empty", TRAIN.replace("{seg}", "{run_empty}"), "is a training run folder without a checkpoint"),
    # eval / sweep
    ("eval-out-dir", EVAL + " --depth-source gt --out {folder}", "--out {folder} is a folder; expected the file"),
    ("eval-under-file", EVAL + " --depth-source gt --out {file}/r.json", "{file} is a file, so nothing"),
    ("eval-severity", EVAL + " --depth-source broken --corruption hole --severity 5 --out {new}", "--severity 5.0: expected a value in [0, 1]"),
    ("eval-max-images", EVAL + " --depth-source gt --max-images 0 --out {new}", "--max-images 0: expected"),
    ("eval-run-empty", EVAL.replace("{seg}", "{run_empty}") + " --depth-source gt --out {new}", "run folder without a checkpoint"),
    ("eval-loose-weights", EVAL + " --depth-source geomprompt --prompt-checkpoint {loose} --out {new}", "has no config.json beside it"),
    ("eval-truncated", EVAL + " --depth-source geomprompt --prompt-checkpoint {truncated} --out {new}", "damaged or truncated"),
    ("sweep-out-file", SWEEP + " --out {file}", "--out {file} is a file"),
    ("sweep-severities", SWEEP + " --out {new} --severities 0.5,5", "--severities 0.5,5.0: expected values in [0, 1]"),
    ("sweep-sources", SWEEP + " --out {new} --sources broken,depth", "--sources takes broken and/or recovery"),
    # bench
    ("bench-out-dir", BENCH + " --out {folder}", "--out {folder} is a folder"),
    ("bench-fast-path", BENCH + " --out {new} --fast-paths warp9", "--fast-paths: unknown path(s) warp9"),
    ("bench-size", BENCH.replace("64x64", "8x8") + " --out {new}", "would be measured as 32x32"),
    ("bench-runs", BENCH.replace("--runs 1", "--runs 0") + " --out {new}", "--runs 0: expected a value >= 1"),
    # export
    ("export-opset", EXPORT + " --opset 3 --out {new}", "--opset 3: expected 14.."),
    ("export-overwrite", EXPORT + " --out {onnx}", "exists and would be replaced: pass --force"),
    ("export-out-dir", EXPORT + " --out {folder}", "--out {folder} is a folder"),
    # report
    ("report-nothing", "report {unrelated} {broken_json} --out {new}", "none of the 2 JSON file(s)"),
    ("report-high-sev", "report {result} --out {new} --high-severity 7", "--high-severity 7.0: expected a value in [0, 1]"),
    ("report-rows", "report {result} --out {new} --rows -1", "--rows -1: expected a value >= 1"),
    ("report-segmenter", "report {result} --out {new} --segmenter dformer_huge", "--segmenter dformer_huge: no result of it"),
    # models
    ("models-nothing", "models nonexistent", "no registered model name contains 'nonexistent'"),
    ("models-typo", "models dformer_bse", "closest: dformer_base"),
    # predict
    ("predict-colour-depth", PREDICT + " --depth {colour} --trust-depth", "is a colour image whose channels differ"),
    ("predict-every", PREDICT + " --every 0", "--every 0: expected a value >= 1"),
    ("predict-out-file", PREDICT.replace("{new}", "{file}"), "--out {file} is a file"),
    # silent before: a setting the method ignores; torch's weights_only advice on a bad file
    ("train-p-clean-geomprompt", TRAIN + " --method geomprompt --p-clean 0.5", "--p-clean 0.5 sets how Recovery's training depth is corrupted; --method geomprompt trains on RGB alone and never reads it"),
    ("train-severity-geomprompt", TRAIN + " --severity-max 0.5", "--severity-max 0.5 sets how Recovery's training depth"),
    ("predict-seg-garbage", PREDICT.replace("{seg}", "{garbage_pth}"), "cannot read {garbage_pth} as a PyTorch checkpoint (it is not a file written by torch.save, or it is damaged)"),
    ("predict-seg-pickled", PREDICT.replace("{seg}", "{module_pth}"), "(it pickles Python objects, e.g. a whole model, not only tensors)"),
]  # fmt: skip

EVAL_GP = EVAL + " --depth-source geomprompt --out {new}"
EVAL_REC = EVAL + " --depth-source recovery --corruption hole --severity 0.5 --out {new}"
BENCH_SEG = BENCH.replace("geomprompt", "dformer_base") + " --segmenter dformer_base --out {new}"
#: A checkpoint of the wrong kind (a segmenter's weights, GeomPrompt, Recovery) for its flag:
#: the advice names the flag that takes it only where the command has one.
KIND_CASES = [
    ("kind-eval-rec-as-prompt", EVAL_GP + " --prompt-checkpoint {recovery}", "--prompt-checkpoint {recovery} holds a GeomPrompt-Recovery checkpoint, but --prompt-checkpoint takes a GeomPrompt module (a `geomprompt train --method geomprompt` run): pass it as --recovery-checkpoint with --depth-source recovery"),
    ("kind-eval-prompt-as-rec", EVAL_REC + " --recovery-checkpoint {prompt}", "pass it as --prompt-checkpoint with --depth-source geomprompt"),
    ("kind-eval-prompt-as-seg", EVAL_GP.replace("{seg}", "{prompt}") + " --prompt-checkpoint {prompt}", "--segmenter-checkpoint {prompt} holds a GeomPrompt checkpoint, but --segmenter-checkpoint takes the frozen segmenter's weights"),
    ("kind-eval-seg-as-prompt", EVAL_GP + " --prompt-checkpoint {seg}", "--prompt-checkpoint {seg} holds a dformer_tiny segmenter checkpoint, but --prompt-checkpoint takes a GeomPrompt module (a `geomprompt train --method geomprompt` run): pass it as --segmenter-checkpoint"),
    ("kind-sweep-prompt-as-rec", SWEEP.replace("--sources broken", "") + " --recovery-checkpoint {prompt} --out {new}", "holds a GeomPrompt checkpoint, but --recovery-checkpoint takes a GeomPrompt-Recovery module (a `geomprompt train --method recovery` run): `geomprompt sweep` takes no GeomPrompt checkpoint"),
    ("kind-sweep-rec-as-seg", SWEEP.replace("{seg}", "{recovery}") + " --out {new}", "pass it as --recovery-checkpoint"),
    ("kind-predict-rec-as-prompt", PREDICT + " --prompt-checkpoint {recovery}", "holds a GeomPrompt-Recovery checkpoint, but --prompt-checkpoint takes a GeomPrompt module (a `geomprompt train --method geomprompt` run): pass it as --recovery-checkpoint"),
    ("kind-predict-prompt-as-seg", PREDICT.replace("{seg}", "{prompt}"), "--segmenter-checkpoint {prompt} holds a GeomPrompt checkpoint, but --segmenter-checkpoint takes the frozen segmenter's weights (an official file or a `geomprompt train-segmenter` run): pass it as --prompt-checkpoint"),
    ("kind-predict-prompt-as-rec", PREDICT + " --recovery-checkpoint {prompt}", "pass it as --prompt-checkpoint"),
    ("kind-export-prompt-as-rec", EXPORT.replace("--prompt-checkpoint", "--recovery-checkpoint") + " --out {new}", "--recovery-checkpoint {prompt} holds a GeomPrompt checkpoint, but --recovery-checkpoint takes a GeomPrompt-Recovery module (a `geomprompt train --method recovery` run): pass it as --prompt-checkpoint"),
    ("kind-export-seg-as-prompt", EXPORT.replace("{prompt}", "{seg}") + " --out {new}", "pass it as --segmenter-checkpoint"),
    ("kind-export-rec-as-seg", EXPORT + " --segmenter dformer_tiny --segmenter-checkpoint {recovery} --out {new}", "--segmenter-checkpoint {recovery} holds a GeomPrompt-Recovery checkpoint, but --segmenter-checkpoint takes the frozen segmenter's weights (an official file or a `geomprompt train-segmenter` run): pass it as --recovery-checkpoint"),
    ("kind-bench-rec-as-prompt", BENCH + " --prompt-checkpoint {recovery} --out {new}", "pass it as --recovery-checkpoint"),
    ("kind-bench-prompt-as-rec", BENCH + " --recovery-checkpoint {prompt} --out {new}", "pass it as --prompt-checkpoint"),
    ("kind-bench-prompt-as-seg", BENCH_SEG.replace("--segmenter-checkpoint", "") + " --segmenter-checkpoint {prompt}", "--segmenter-checkpoint {prompt} holds a GeomPrompt checkpoint, but --segmenter-checkpoint takes the frozen segmenter's weights (an official file or a `geomprompt train-segmenter` run): pass it as --prompt-checkpoint"),
    ("kind-train-prompt-as-seg", TRAIN.replace("{seg}", "{prompt}"), "`geomprompt train` takes no GeomPrompt checkpoint"),
]  # fmt: skip
CASES += KIND_CASES


def _argv(template: str, world: dict[str, str], new: Path) -> list[str]:
    return shlex.split(template.format(**world, new=new))


@pytest.mark.parametrize(
    ("template", "fragment"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input_is_one_clear_line(world, tmp_path, capsys, monkeypatch, template, fragment):
    monkeypatch.delenv("GEOMPROMPT_DEBUG", raising=False)
    new = tmp_path / "new"
    argv = _argv(template, world, new)
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith(f"geomprompt {argv[0]}: error: ")]
    assert code == 2, err
    assert "Traceback" not in err
    assert len(lines) == 1, err
    assert fragment.format(**world, new=new) in lines[0], err
    assert not new.exists() and not new.with_suffix(".onnx").exists()  # checked before writing


@pytest.mark.parametrize(
    ("template", "fragment"), [c[1:] for c in KIND_CASES], ids=[c[0] for c in KIND_CASES]
)
def test_wrong_kind_of_checkpoint_advises_only_flags_the_command_has(
    world, tmp_path, capsys, template, fragment
):
    from geomprompt.cli import build_parser

    argv = _argv(template, world, tmp_path / "new")
    assert main(argv) == 2
    line = next(x for x in capsys.readouterr().err.splitlines() if ": error: " in x)
    commands = next(a for a in build_parser()._actions if a.dest == "command").choices
    own = set(commands[argv[0]]._option_string_actions)
    advice = re.sub(r"`[^`]*`", "", line)  # a quoted command line is another command's
    named = set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", advice))
    assert named and named <= own, f"{argv[0]} has no {sorted(named - own)}: {line}"
    assert "--segmenter " not in line  # never 'pass --segmenter geomprompt_vits16'


# ------------------------------------------------------------------------ warnings, notes
def test_crop_larger_than_every_image_is_said_with_sizes_in_hxw(world, tmp_path, capsys):
    argv = _argv(TRAIN.replace("--crop 32x32", "--crop 480x480 --scales 1,1.5"), world, tmp_path)
    assert main([*argv, "--encoder", "vit_nonsense"]) == 2  # stops before any model is built
    err = capsys.readouterr().err
    assert (
        "geomprompt train: warning: --crop 480x480 (HxW) is larger than every training image" in err
    )
    assert "largest image 32x48, 48x72 scaled" in err and "pass --crop 32x48 or smaller" in err
    images = [Path(world["data"]) / "RGB" / "0000.jpg"]
    assert checks.crop_note((48, 72), [1.5], images) is None  # fits at the largest scale
    assert checks.crop_note((48, 73), [1.5], images) is not None


def test_16_bit_millimetres_are_said_with_the_numbers(world, tmp_path, capsys):
    from geomprompt.data.dataset import depth_scale_note

    def note(path) -> str | None:
        return depth_scale_note(np.asarray(Image.open(path)), f"depth {path}")

    said = note(world["mm16"])
    assert said and "values 0..3825" in said and "d/256 = 0..14" in said
    assert "round(255 * d / d.max())" in said
    full = tmp_path / "full16.png"
    Image.fromarray(np.linspace(0, 65535, 64).reshape(8, 8).astype(np.uint16)).save(full)
    assert note(full) is None  # 16-bit spanning the range: as the dataset
    assert note(Path(world["data"]) / "Depth" / "0000.png") is None  # 8-bit
    # predict warns once, before the models are loaded (here the checkpoint is missing)
    argv = _argv(PREDICT.replace("{seg}", "{new}.pth"), world, tmp_path / "out")
    assert main([*argv, "--depth", world["mm16"], "--trust-depth"]) == 2
    err = capsys.readouterr().err
    assert err.count("geomprompt predict: warning: depth") == 1 and "0..3825" in err


def test_16_bit_millimetres_are_said_once_per_command_run_by_the_decoder(world, tmp_path, capfd):
    """Every depth file of the split is in millimetres: the decoder (in the main process and in
    the data-loader workers alike) says so once per command run, not once per file or process."""
    data = tmp_path / "mm"
    shutil.copytree(world["data"], data)
    for png in sorted((data / "Depth").glob("*.png")):
        depth = np.asarray(Image.open(png)).astype(np.uint16) * 15  # 0..3825: millimetres
        Image.fromarray(depth).save(png)
    argv = _argv(EVAL.replace("{data}", str(data)), world, tmp_path)
    argv = [*argv, "--depth-source", "gt", "--workers", "2", "--out", str(tmp_path / "r.json")]
    argv.append("--force")  # the second run replaces the first one's result
    for _ in range(2):  # the second run of a command in the same process says it again
        assert main(argv) == 0
        err = capfd.readouterr().err
        assert err.count("warning:") == 1, err
        assert "geomprompt eval: warning: depth map " in err and "is 16-bit with values" in err
    from geomprompt.data import RGBDDataset
    from geomprompt.data.dataset import decode_depth

    with pytest.warns(UserWarning, match="millimetres"):  # library use: a Python warning
        checks.begin_command(None)
        RGBDDataset(data, "test")
    assert decode_depth(np.full((4, 4), 40000, np.uint16)).max() == 156  # no note: full range


def test_eval_of_a_killed_run_says_it_uses_last(world, tmp_path, capsys):
    argv = _argv(EVAL.replace("{seg}", "{run_killed}"), world, tmp_path)
    assert main([*argv, "--depth-source", "gt", "--out", str(tmp_path / "r.json")]) == 0
    err = capsys.readouterr().err
    last = Path(world["run_killed"]) / "last"
    assert f"the run has no best/ checkpoint (it stopped before its first validation), so its last/ checkpoint {last} is used" in err  # fmt: skip


def test_a_run_that_wrote_no_checkpoint_starts_again_without_force(world, tmp_path, capsys):
    from geomprompt.training.cli import _restartable

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text("epochs: 1\n")
    (run / "tb").mkdir()
    assert _restartable(str(run), resume=False, force=False)
    assert not _restartable(str(run), resume=True, force=False)
    (run / "notes.txt").write_text("mine")
    assert not _restartable(str(run), resume=False, force=False)  # not only a run's files
    (run / "notes.txt").unlink()
    (run / "last").mkdir()
    assert not _restartable(str(run), resume=False, force=False)  # it has a checkpoint
    (run / "last").rmdir()
    # through the command: the retry gets past the run folder (then fails on its batch size)
    argv = _argv(SEGTRAIN, world, run) + ["--out", str(run), "--effective-batch", "64"]
    assert main(argv) == 2
    out, err = capsys.readouterr()
    assert "stopped before its first checkpoint" in out and "starting it again" in out
    assert "already holds a run" not in err and "one optimizer step needs 64 images" in err


def test_synth_force_replaces_the_old_dataset_without_stale_images(tmp_path, capsys):
    out = tmp_path / "ds"
    assert main(["synth", "--out", str(out), "--train", "3", "--test", "1", "--size", "32x32"]) == 0
    assert len(list((out / "RGB").iterdir())) == 4
    again = ["synth", "--out", str(out), "--train", "1", "--test", "1", "--size", "32x32"]
    assert main(again) == 2
    assert "already holds a dataset" in capsys.readouterr().err
    assert len(list((out / "RGB").iterdir())) == 4  # untouched
    assert main([*again, "--force"]) == 0
    assert sorted(p.name for p in (out / "RGB").iterdir()) == [
        "test_000000.jpg",
        "train_000000.jpg",
    ]
    assert (out / "train.txt").read_text() == "RGB/train_000000.jpg\n"


def test_export_keeps_a_graph_that_fails_verification_aside(world, tmp_path, capsys, monkeypatch):
    import geomprompt.export.onnx as gx

    def failing(path, wrapper, sizes, atol, rtol):
        checks_ = [{"hw": list(hw), "max_abs_diff": 1.0, "bound": 0.1, "ok": False} for hw in sizes]
        return {"passed": False, "rule": "max|onnx - eager| <= bound", "checks": checks_}

    monkeypatch.setattr(gx, "verify_onnx", failing)
    out = tmp_path / "g.onnx"
    argv = _argv(EXPORT, world, tmp_path)
    assert main([*argv, "--out", str(out)]) == 1
    captured = capsys.readouterr()
    failed = tmp_path / "g.failed.onnx"
    assert not out.exists() and failed.is_file() and (tmp_path / "g.failed.config.yaml").is_file()
    assert not (tmp_path / "g.unverified.onnx").exists()
    assert f"the graph is kept as {failed} for inspection and {out} was not written" in captured.out
    assert f"verification FAILED: graph kept as {failed}" in captured.err
    # with --force over an existing graph, a failing one leaves the old graph as it was
    out.write_bytes(b"old graph")
    assert main([*argv, "--out", str(out), "--force"]) == 1
    assert out.read_bytes() == b"old graph" and "left as it was" in capsys.readouterr().out


def test_report_names_each_skipped_file_and_why(world, tmp_path, capsys):
    argv = ["report", world["result"], world["unrelated"], world["broken_json"]]
    assert main([*argv, "--out", str(tmp_path / "rep")]) == 0
    err = capsys.readouterr().err
    assert f"skipped {world['unrelated']}: holds no eval / sweep result" in err
    assert f"skipped {world['broken_json']}: not valid JSON" in err
    assert world["result"] not in err

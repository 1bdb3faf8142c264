"""Bad inputs a new user tried, second round: each is one clear line, exit 2, before any long
work, and nothing of the user's is changed.

The table runs the console script in this process (``geomprompt.cli.main``). Every case must
exit 2 with one ``geomprompt CMD: error: ...`` line holding its fragment, print no traceback,
create nothing at the fresh path ``{new}``, and leave every file of the shared world (the
dataset, the run folders and their ``config.yaml``, the results) byte for byte as it was.
Cases that need their own set-up (a resume, a warning, a dataset with a bad label) follow.
"""

from __future__ import annotations

import hashlib
import json
import shlex
import shutil
from pathlib import Path

import pytest
import torch
from PIL import Image

from geomprompt import checks
from geomprompt.cli import build_parser, main
from geomprompt.config import config_from_args, write_config
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from helpers import tiny_prompt, write_tiny_dataset

LONG = "n" * 300  # longer than any file system allows for one name


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, str]:
    """``d`` (a dataset), ``S`` (a train-segmenter run folder) and the files the table names."""
    root = tmp_path_factory.mktemp("bad2")
    paths: dict[str, Path] = {"root": root}
    paths["d"] = write_tiny_dataset(root / "d", n_train=6, n_test=2, size=(32, 48))
    torch.manual_seed(0)
    seg = create_model("dformer_tiny", num_classes=4, decoder_channels=32)
    paths["S"] = root / "S"
    save_pretrained(seg, paths["S"] / "best", task="segmenter")
    shutil.copytree(paths["S"] / "best", paths["S"] / "last")
    argv = f"train-segmenter --data {paths['d']} --segmenter dformer_tiny --crop 32x48 --out "
    argv += f"{paths['S']} --batch-size 2 --effective-batch 2 --epochs 1 --lr 1e-4"
    paths["S_argv"] = argv  # type: ignore[assignment]
    write_config(_parsed(argv), paths["S"] / "config.yaml")
    paths["prompt"] = save_pretrained(
        tiny_prompt(), root / "prompt", method="geomprompt", segmenter="dformer_tiny"
    )
    paths["recovery"] = save_pretrained(
        tiny_prompt("geomprompt_recovery_vits16"),
        root / "recovery",
        method="recovery",
        segmenter="dformer_tiny",
    )
    # a checkpoint whose config.json is a JSON list
    paths["listck"] = root / "listck"
    shutil.copytree(paths["S"] / "best", paths["listck"])
    (paths["listck"] / "config.json").write_text("[1, 2]")
    # results: one as eval writes it, one without 'segmenter', one with a word for its mIoU
    result = {"segmenter": "dformer_tiny", "depth_source": "gt", "protocol": "single"}
    result.update(miou=0.5, miou_present=0.5, pixel_accuracy=0.6, mean_accuracy=0.5)
    paths["result"] = root / "results" / "gt.json"
    paths["result"].parent.mkdir()
    paths["result"].write_text(json.dumps(result))
    paths["no_seg"] = root / "no_seg.json"
    paths["no_seg"].write_text(json.dumps({k: v for k, v in result.items() if k != "segmenter"}))
    paths["miou_word"] = root / "miou_word.json"
    paths["miou_word"].write_text(json.dumps({**result, "miou": "high"}))
    # a report folder (its config.yaml names `geomprompt report`)
    paths["report"] = root / "report"
    assert main(["report", str(paths["result"]), "--out", str(paths["report"])]) == 0
    # a router naming an estimator it does not hold
    from geomprompt.routing.router import Router

    router = Router.default().save(root / "router")
    data = json.loads(router.read_text())
    router.write_text(json.dumps({**data, "estimator": "oracle"}))
    paths["router"] = router.parent
    # YAML settings with an infinite learning rate; a plain file; an image
    paths["inf_yaml"] = root / "inf.yaml"
    paths["inf_yaml"].write_text("lr: .inf\n")
    paths["file"] = root / "a_file"
    paths["file"].write_text("not a folder")
    paths["image"] = paths["d"] / "RGB" / "0000.jpg"
    return {k: str(v) for k, v in paths.items()}


def _parsed(argv: str):
    """The config a command line resolves to (as the console script builds it)."""
    from geomprompt.training.config import SegmenterTrainConfig

    return config_from_args(build_parser().parse_args(shlex.split(argv)), SegmenterTrainConfig)


def snapshot(root: str | Path) -> dict[str, str]:
    """Every file under ``root`` and the digest of its bytes."""
    files = sorted(p for p in Path(root).rglob("*") if p.is_file())
    return {str(p): hashlib.sha1(p.read_bytes()).hexdigest() for p in files}


def run_cli(argv: list[str], capsys) -> tuple[int, str, list[str]]:
    """``main(argv)``: its exit code, its stderr and the error lines in it."""
    code = main(argv)
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith(f"geomprompt {argv[0]}: error: ")]
    return code, err, lines


SEG = "train-segmenter --data {d} --segmenter dformer_tiny --crop 32x48 --workers 0"
TRAIN = "train --data {d} --segmenter dformer_tiny --segmenter-checkpoint {S} --crop 32x48"
TRAIN += " --encoder vit_tiny_patch16_224 --image-size 64 --workers 0 --out {new}"
EVAL = "eval --data {d} --segmenter dformer_tiny --segmenter-checkpoint {S} --protocol single"
EVAL += " --no-progress --workers 0"
GT = EVAL + " --depth-source gt"
SWEEP = "sweep --data {d} --segmenter dformer_tiny --segmenter-checkpoint {S} --sources broken"
SWEEP += " --corruptions hole --severities 0.5 --no-progress --workers 0 --out {new}"
PREDICT = "predict {image} --segmenter dformer_tiny --segmenter-checkpoint {S}"
EXPORT = "export --prompt-checkpoint {prompt} --example-size 64x64"
RO = "/sys/geomprompt-test"  # read-only even for root

CASES = [
    # sizes that cannot fit in memory, outputs that cannot be written
    ("synth-size-memory", "synth --out {new} --size 100000x100000 --train 1 --test 1", "--size 100000x100000: generating 1 image(s) at a time needs about"),
    ("ro-synth", f"synth --out {RO}/d --train 1 --test 1", f"--out {RO}/d: /sys is not writable"),
    ("ro-eval", GT + f" --out {RO}/r.json", f"--out {RO}/r.json: /sys is not writable"),
    ("ro-predict", PREDICT + f" --out {RO}/p", "/sys is not writable"),
    ("ro-train-segmenter", SEG + f" --out {RO}/run", "/sys is not writable"),
    ("ro-export", EXPORT + f" --out {RO}/g.onnx", "/sys is not writable"),
    ("long-synth", f"synth --out {{root}}/{LONG} --train 1 --test 1", "bytes, longer than the"),
    ("long-eval", GT + f" --out {{root}}/{LONG}.json", "bytes, longer than the"),
    # segmenters, learning rates, checkpoints, scales
    ("seg-not-a-segmenter", SEG + " --segmenter geomprompt_vits16 --out {new}", "--segmenter geomprompt_vits16 is not a segmenter"),
    ("lr-1e30", SEG + " --lr 1e30 --out {new}", "--lr 1e+30: expected a value in (0, 1]"),
    ("lr-inf", SEG + " --lr inf --out {new}", "--lr inf: expected a finite number"),
    ("lr-nan", SEG + " --lr nan --out {new}", "--lr nan: expected a finite number"),
    ("lr-yaml-inf", SEG + " --config {inf_yaml} --out {new}", "--lr inf: expected a finite number"),
    ("lr-decoder-inf", TRAIN + " --lr-decoder inf", "--lr-decoder inf: expected a finite number"),
    ("config-json-list-eval", GT.replace("{S}", "{listck}") + " --out {new}", "listck/config.json holds a JSON list"),
    ("config-json-list-predict", PREDICT.replace("{S}", "{listck}") + " --out {new}", "listck/config.json holds a JSON list"),
    ("eval-scales-tiny", GT + " --scales 0.001 --out {new}", "--scales 0.001 makes the 32x48 images 0x0"),
    # report: results that are not what eval writes
    ("report-no-segmenter", "report {no_seg} --out {new}", "result {no_seg} has no 'segmenter'"),
    ("report-miou-word", "report {miou_word} --out {new}", "result {miou_word}: 'miou' is 'high', expected a number"),
    # a router naming an estimator it does not hold: at load, before any image
    ("router-estimator-eval", EVAL + " --depth-source auto --prompt-checkpoint {prompt} --recovery-checkpoint {recovery} --router {router} --out {new}", "uses the estimator 'oracle', but holds no health estimator"),
    # outputs that belong to another command
    ("predict-out-run", PREDICT + " --out {S}", "--out {S} is a training run folder"),
    ("report-out-run", "report {result} --out {S}", "--out {S} is a training run folder"),
    ("demo-out-run", "demo --out {S} --quick --sequential", "--out {S} is a training run folder"),
    ("predict-out-report", PREDICT + " --out {report}", "holds the results of `geomprompt report`"),
    ("seg-out-dataset", SEG + " --out {d}", "--out {d} is a dataset folder"),
    ("seg-out-dataset-force", SEG + " --out {d} --force", "--out {d} is a dataset folder"),
    ("synth-out-run", "synth --out {S} --train 1 --test 1", "--out {S} is a training run folder"),
    ("synth-out-run-force", "synth --out {S} --train 1 --test 1 --force", "--out {S} is a training run folder"),
    ("eval-out-existing", GT + " --out {result}", "{result} exists and would be replaced: pass --force"),
    # options the chosen source or ablation does not take
    ("eval-gt-severity", GT + " --severity 0.3 --out {new}", "--severity applies to the broken and recovery sources only, not gt"),
    ("eval-gt-recovery", GT + " --recovery-checkpoint {recovery} --out {new}", "--recovery-checkpoint is only used by the geomprompt / recovery sources, not gt"),
    ("ablation-tv-weight", TRAIN + " --ablation no_regularisers --tv-weight 0.1", "--ablation no_regularisers sets --tv-weight to 0.0, but --tv-weight 0.1 was given"),
    ("ablation-adapter", TRAIN + " --ablation no_adapter --use-adapter", "--ablation no_adapter sets --use-adapter to False, but --use-adapter was given"),
    # empty lists, references a sweep cannot draw
    ("bench-models-empty", "bench --models '' --out {new}", "--models: expected at least one row to measure"),
    ("reproduce-experiments-empty", "reproduce --print --experiments ''", "--experiments: expected at least one experiment"),
    ("sweep-references-geomprompt", SWEEP + " --references geomprompt", "--references geomprompt: a sweep draws clean references that need no model"),
    ("sweep-references-da2", SWEEP + " --references da2", "--references da2: a sweep draws"),
    ("sweep-references-typo", SWEEP + " --references gt,zeroes", "--references zeroes (did you mean zeros?)"),
    # paths of the wrong kind, errors in flags
    ("data-file", SEG + " --data {file} --out {new}", "dataset folder {file} is a file; expected a folder"),
    ("config-dir", SEG + " --config {d} --out {new}", "--config {d} is a folder; expected a YAML file"),
    ("demo-out-file", "demo --out {file} --quick", "--out {file} is a file; expected a folder"),
    ("eval-split-missing", GT + " --split nosuch --out {new}", "(--split, --val-split of training)"),
    ("demo-data-not-dataset", "demo --out {new} --data {S} --quick --sequential", "--data {S}: "),
    ("export-calibration-onnx", EXPORT + " --calibration-data {d} --out {new}.onnx", "--calibration-data is read by --format openvino --quantize int8 only"),
    # found while trying the commands above
    ("eval-scales-huge", GT + " --scales 0.5,300 --out {new}", "--scales 300 makes the 32x48 images 9600x14400, more than fits in memory"),
    ("train-scales-tiny", SEG + " --scales 0.1,1 --out {new}", "--scales 0.1 makes the 32x48 images 3x5"),
    ("seg-val-split-missing", SEG + " --val-split nosuch.txt --out {new}", "given to --split (--val-split of training)"),
    ("export-calibration-file", EXPORT + " --format openvino --quantize int8 --calibration-data {file} --out {new}.xml", "--calibration-data {file}: dataset folder {file} is a file"),
    # a router fitted on a stream of one condition (here one frame) cannot route by health
    ("fit-router-one-frame", "fit-router --data {d} --segmenter dformer_tiny --segmenter-checkpoint {S} --prompt-checkpoint {prompt} --recovery-checkpoint {recovery} --val-split test --max-images 1 --out {new}", "has 1 frame(s), all of depth condition scale_shift: a router fitted on it cannot tell when to leave the sensor depth"),
]  # fmt: skip


@pytest.mark.parametrize(
    ("template", "fragment"), [c[1:] for c in CASES], ids=[c[0] for c in CASES]
)
def test_bad_input_is_one_line_and_changes_nothing(
    world, tmp_path, capsys, monkeypatch, template, fragment
):
    monkeypatch.delenv("GEOMPROMPT_DEBUG", raising=False)
    new = tmp_path / "new"
    argv = shlex.split(template.format(**world, new=new))
    before = snapshot(world["root"])
    code, err, lines = run_cli(argv, capsys)
    assert code == 2, err
    assert "Traceback" not in err and "Errno" not in err, err
    assert len(lines) == 1, err
    assert fragment.format(**world, new=new) in lines[0], err
    assert not list(tmp_path.iterdir()), "written before the check"
    assert snapshot(world["root"]) == before, "a file of the user's was changed"


@pytest.mark.parametrize(
    "change", ["--data {other}", "--batch-size 1", "--lr 1e-3", "--crop 16x16"]
)
def test_train_segmenter_resume_with_other_settings_is_refused(world, tmp_path, capsys, change):
    other = write_tiny_dataset(tmp_path / "other", n_train=6, n_test=2, size=(32, 48))
    argv = shlex.split(world["S_argv"] + " --resume " + change.format(other=other))
    before = snapshot(world["S"])
    code, err, lines = run_cli(argv, capsys)
    assert code == 2 and len(lines) == 1, err
    flag_name = change.split()[0]
    assert f"--resume: {world['S']} was started with other settings ({flag_name} " in lines[0]
    assert "add --force to go on with these" in lines[0]
    assert snapshot(world["S"]) == before  # config.yaml, best/, last/ as they were


def test_train_segmenter_resume_force_goes_on_with_the_new_settings(world, monkeypatch, capsys):
    """``--resume --force`` passes the settings check and reaches the training with both."""
    import geomprompt.training.loop as loop

    calls = []
    monkeypatch.setattr(loop, "fit", lambda task, cfg, **kw: calls.append((cfg, kw)) or {})
    assert main(shlex.split(world["S_argv"] + " --resume --force --lr 1e-3")) == 0, capsys
    ((cfg, kw),) = calls
    assert cfg.lr == 1e-3 and kw == {"resume": True, "force": True}
    # the same settings resume without --force
    calls.clear()
    assert main(shlex.split(world["S_argv"] + " --resume --workers 0")) == 0
    assert calls[0][1] == {"resume": True, "force": False}


def test_refused_train_resume_keeps_the_runs_config(world, tmp_path, capsys):
    """A ``train --resume`` whose ``last/`` weights do not fit the module is refused, and the
    run's ``config.yaml`` is not rewritten with the refused settings."""
    from geomprompt.training.config import PromptTrainConfig, apply_ablation

    run = tmp_path / "run"
    argv = TRAIN.format(**world, new=run) + " --epochs 2 --batch-size 2 --effective-batch 2"
    cfg = config_from_args(build_parser().parse_args(shlex.split(argv)), PromptTrainConfig)
    shutil.copytree(Path(world["S"]) / "last", run / "last")  # a segmenter's weights
    torch.save({"step": 1}, run / "last" / "trainer_state.pt")
    config = write_config(apply_ablation(cfg), run / "config.yaml")
    before = config.read_bytes()
    code, err, lines = run_cli([*shlex.split(argv), "--resume", "--checkpoint-every", "7"], capsys)
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert config.read_bytes() == before


def test_crop_advice_for_scales_below_one_is_a_crop_that_fits(world):
    """``--crop 32x32 --scales 0.25,0.5`` on 32x48 images: the advice is the scaled size."""
    images = sorted((Path(world["d"]) / "RGB").glob("*.jpg"))
    note = checks.crop_note((32, 32), [0.25, 0.5], images)
    assert "largest image 32x48, 16x24 scaled" in note
    assert "pass --crop 16x24 or smaller (or --scales up to 1)" in note


def test_label_errors_name_the_file_and_no_library_keyword(world, tmp_path, capsys):
    data = Path(shutil.copytree(world["d"], tmp_path / "data"))
    label = data / "labels" / "0006.png"  # a test image's label: value 9 with 4 classes
    Image.open(label).point(lambda v: 9 if v == 1 else v).save(label)
    argv = shlex.split(GT.format(**{**world, "d": data}) + f" --out {tmp_path / 'r.json'}")
    code, err, lines = run_cli(argv, capsys)
    assert code == 2 and len(lines) == 1, err
    assert f"label map {label} holds value 9" in lines[0]
    assert f"add a classes.txt to {data} listing every class" in lines[0]
    assert "classes=" not in lines[0] and "split=" not in err


def test_bad_validation_label_stops_training_before_the_first_epoch(world, tmp_path, capsys):
    """A validation label above the class count is found before any training step."""
    data = Path(shutil.copytree(world["d"], tmp_path / "data"))
    label = data / "labels" / "0007.png"  # in test.txt, the validation split below
    Image.open(label).point(lambda v: 9 if v == 1 else v).save(label)
    run = tmp_path / "run"
    argv = SEG.format(d=data) + f" --out {run} --val-split test --batch-size 2 --effective-batch 2"
    argv += " --epochs 1"
    code, err, lines = run_cli(shlex.split(argv), capsys)
    assert code == 2 and len(lines) == 1, err
    assert f"label map {label} holds value 9" in lines[0]
    assert (
        "epoch 1" not in err and not (run / "last").exists() and not (run / "config.yaml").exists()
    )


def test_a_run_refused_before_training_writes_no_config(world, tmp_path, capsys):
    """An effective batch larger than the split: refused, and the run folder holds no
    ``config.yaml`` (so a corrected command starts there without --force)."""
    run = tmp_path / "run"
    argv = SEG.format(**world) + f" --out {run} --batch-size 2 --effective-batch 64 --epochs 1"
    code, err, lines = run_cli(shlex.split(argv), capsys)
    assert code == 2 and len(lines) == 1 and "one optimizer step needs 64 images" in lines[0]
    assert not (run / "config.yaml").exists()


def test_a_training_that_stops_is_one_line_naming_what_was_kept(
    world, tmp_path, monkeypatch, capsys
):
    """A training stopped by a non-finite loss says so in one line (exit 2, no traceback), and
    names ``last/`` only when the run has one."""
    import geomprompt.training.loop as loop

    run = tmp_path / "run"

    def diverge(task, cfg, **kw):
        raise loop.TrainingError(f"non-finite loss at optimizer step 1; {loop._kept(run)}")

    monkeypatch.setattr(loop, "fit", diverge)
    argv = shlex.split(SEG.format(**world) + f" --out {run} --lr 0.5")
    code, err, lines = run_cli(argv, capsys)
    assert code == 2 and len(lines) == 1 and "Traceback" not in err, err
    assert f"no checkpoint was written to {run} yet" in lines[0] and "last" not in lines[0]
    (run / "last").mkdir(parents=True)
    assert f"the last good checkpoint is {run / 'last'}" in loop._kept(run)

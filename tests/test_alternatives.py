"""``geomprompt alternatives`` with tiny random models on a tiny sequence folder (also the
dataset): the table's rows and columns, the relations between its cells, the corrupted depth
being ``eval --depth-source broken``'s draw, holding the last good depth, and the checks of its
segmenter runs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from geomprompt.cli import main
from geomprompt.data.synth.sequences import SequenceOptions, generate_sequences
from geomprompt.evaluation.alternatives import (
    ROW_KEYS,
    AlternativesConfig,
    alternatives_markdown,
    alternatives_summary,
    run_alternatives,
)
from geomprompt.evaluation.alternatives.checks import start_alternatives
from geomprompt.evaluation.alternatives.hold import held_depths
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.routing.router import Router

TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64}
# seed 95: the test split has clean, dropped and quantize frames (see tests/test_sequences.py)
N, F, SIZE, SEED = 5, 8, (48, 64), 95
SEG_META = {"task": "segmenter", "depth_encoding": "minmax8"}


def _segmenter(seed: int):
    """A random DFormer-tiny whose labels vary with the depth it is given (layer scales at 1, a
    zero-mean classifier)."""
    torch.manual_seed(seed)
    seg = create_model("dformer_tiny", num_classes=12)
    with torch.no_grad():
        for name, p in seg.named_parameters():
            if "layer_scale" in name:
                p.fill_(1.0)
        w = seg.decode_head.conv_seg.weight
        w.sub_(w.mean(1, keepdim=True))
    return seg


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("alternatives")
    generate_sequences(root / "seqs", SequenceOptions(N, F, SIZE, SEED))
    meta = {"segmenter": "dformer_tiny"}
    torch.manual_seed(2)
    save_pretrained(
        create_model("geomprompt_vits16", **TINY), root / "prompt", method="geomprompt", **meta
    )
    save_pretrained(
        create_model("geomprompt_recovery_vits16", **TINY), root / "rec", method="recovery", **meta
    )
    (root / "prompt" / "summary.json").write_text(json.dumps({"steps": 100, "seconds": 60.0}))
    (root / "rec" / "summary.json").write_text(json.dumps({"steps": 50, "seconds": 30.0}))
    save_pretrained(_segmenter(2), root / "seg", **SEG_META, depth_input="gt", modality_dropout=0)
    save_pretrained(_segmenter(3), root / "drop", **SEG_META, depth_input="gt",
                    modality_dropout=0.5)  # fmt: skip
    save_pretrained(_segmenter(4), root / "rgb", **SEG_META, depth_input="zeros",
                    modality_dropout=0)  # fmt: skip
    return root


def _cfg(root, out, **kw):
    base = dict(
        data=str(root / "seqs"), segmenter="dformer_tiny", segmenter_checkpoint=str(root / "seg"),
        prompt_checkpoint=str(root / "prompt"), recovery_checkpoint=str(root / "rec"),
        corruptions=["quantize", "noise"], severity=0.6, protocol="single", max_images=4,
        device="cpu", precision="fp32", progress=False, out=str(out),
    )  # fmt: skip
    return AlternativesConfig(**{**base, **kw})


@pytest.fixture(scope="module")
def full(root, tmp_path_factory):
    """Every row: the two extra segmenters and the sequences column."""
    out = tmp_path_factory.mktemp("alt_full")
    cfg = _cfg(root, out, dropout_checkpoint=str(root / "drop"),
               rgb_only_checkpoint=str(root / "rgb"), sequences=str(root / "seqs"))  # fmt: skip
    return run_alternatives(cfg), out


def _rows(result):
    return {r["key"]: r for r in result["rows"]}


def test_table_has_the_rows_and_columns_given(full, root, tmp_path):
    # sabotage: the sequences column left out -> the conditions lack "sequences"
    res, out = full
    assert res["conditions"] == ["clean", "missing", "quantize 0.6", "noise 0.6", "sequences"]
    assert [r["key"] for r in res["rows"]] == list(ROW_KEYS)
    assert json.loads((out / "alternatives.json").read_text()) == res
    assert res["frames"] == {"clean": 4, "missing": 4, "quantize 0.6": 4, "noise 0.6": 4,
                             "sequences": 4}  # fmt: skip
    rows = _rows(res)
    assert [c for c, v in rows["hold"]["miou"].items() if v is not None] == ["sequences"]
    for key in ROW_KEYS:
        if key != "hold":
            assert all(v is not None for v in rows[key]["miou"].values()), key
    text = (out / "alternatives.md").read_text()
    assert "| " + rows["hold"]["label"] + " | — | — |" in text
    assert all(line in text for line in alternatives_summary(res))
    assert alternatives_markdown(res) + "\n" == text
    assert (out / "config.yaml").read_text().startswith("# geomprompt alternatives")
    # without the extra checkpoints and the sequences: their rows and column are left out;
    # a router that chose always-Recovery: auto is Recovery everywhere, its fit time counted
    fixed = Router.default()
    fixed.fixed = "recovery"
    fixed.save(tmp_path / "router")
    (tmp_path / "router" / "fit.json").write_text(json.dumps({"seconds": 9.0}))
    small = run_alternatives(_cfg(root, tmp_path / "out", corruptions=["noise"], max_images=2,
                                  router=str(tmp_path / "router")))  # fmt: skip
    assert small["conditions"] == ["clean", "missing", "noise 0.6"]
    assert [r["key"] for r in small["rows"]] == ["sensor", "zeros", "geomprompt", "recovery",
                                                 "auto"]  # fmt: skip
    assert small["router_chosen"] == "always-recovery"
    rows = _rows(small)
    assert rows["auto"]["miou"] == rows["recovery"]["miou"]
    assert rows["auto"]["extra_training"] == {"steps": 150, "seconds": 99.0}


def test_known_relations_between_cells(full):
    # sabotage: zeros taken from the clean column -> the zeros row differs from sensor@missing
    res, _ = full
    rows = _rows(res)
    data_cols = [c for c in res["conditions"] if c != "sequences"]
    sensor, zeros = rows["sensor"]["miou"], rows["zeros"]["miou"]
    assert all(zeros[c] == sensor["missing"] for c in data_cols)
    assert sensor["clean"] != sensor["missing"]  # the segmenter does see the depth
    assert len({rows["geomprompt"]["miou"][c] for c in data_cols}) == 1
    assert len({rows["rgb_only"]["miou"][c] for c in data_cols}) == 1
    assert len({rows["modality_dropout"]["miou"][c] for c in data_cols}) > 1
    # the default router sends missing depth to GeomPrompt
    assert rows["auto"]["miou"]["missing"] == rows["geomprompt"]["miou"]["missing"]
    assert res["router_chosen"] == "fitted:stats"


def test_costs(full):
    # sabotage: auto's parameters those of GeomPrompt alone
    rows = _rows(full[0])
    gp, rec = rows["geomprompt"]["extra_parameters"], rows["recovery"]["extra_parameters"]
    assert gp > 0 and rec > 0 and rows["auto"]["extra_parameters"] == gp + rec
    seg = sum(p.numel() for p in create_model("dformer_tiny", num_classes=12).parameters())
    assert rows["rgb_only"]["extra_parameters"] == seg
    assert rows["rgb_only"]["extra_memory_mib"] == round(4 * seg / 2**20, 2)
    for key in ("sensor", "zeros", "hold", "modality_dropout"):
        assert rows[key]["extra_parameters"] == 0
    assert [k for k, r in rows.items() if r["changes_deployed_model"]] == ["modality_dropout"]
    assert rows["geomprompt"]["extra_training"] == {"steps": 100, "seconds": 60.0}
    assert rows["auto"]["extra_training"] == {"steps": 150, "seconds": 90.0}
    assert rows["modality_dropout"]["extra_training"] is None  # no summary.json: unknown


def test_every_row_sees_evals_depth_draws(root, tmp_path):
    # sabotage: the corruption columns at 0.9 x --severity -> not eval's broken depth
    from geomprompt.evaluation.alternatives.compute import ExtraModels, data_columns
    from geomprompt.evaluation.evaluate import evaluate, load_frozen_segmenter
    from geomprompt.evaluation.routed.routes import load_routing
    from geomprompt.routing.router import load_router

    cfg = _cfg(root, tmp_path, max_images=3)
    mods = load_routing(cfg)
    extras = ExtraModels(*(load_frozen_segmenter("dformer_tiny", str(root / n), mods.device)
                           for n in ("drop", "rgb")))  # fmt: skip
    sums, n = data_columns(cfg, mods, extras, load_router(None))
    assert n == 3

    def cm(model, **kw):
        got = evaluate(str(root / "seqs"), "dformer_tiny", str(root / model), protocol="single",
                       max_images=3, device="cpu", precision="fp32", progress=False, **kw)  # fmt: skip
        return np.array(got["confusion_matrix"])

    for kind in ("quantize", "noise"):
        broken = {"depth_source": "broken", "corruption": kind, "severity": 0.6}
        assert np.array_equal(sums[f"{kind} 0.6"]["sensor"], cm("seg", **broken))
        assert np.array_equal(sums[f"{kind} 0.6"]["modality_dropout"], cm("drop", **broken))
    assert np.array_equal(sums["clean"]["sensor"], cm("seg"))
    assert np.array_equal(sums["missing"]["sensor"], cm("seg", depth_source="zeros"))
    assert np.array_equal(sums["noise 0.6"]["rgb_only"], cm("rgb", depth_source="zeros"))
    assert not np.array_equal(sums["noise 0.6"]["sensor"], sums["clean"]["sensor"])


def test_summary_lines_from_the_numbers():
    # sabotage: the best row taken as the first row -> the best is sensor, not rgb_only
    def row(key, **miou):
        return {"key": key, "miou": miou}

    result = {"conditions": ["missing", "clean"], "rows": [
        row("sensor", missing=10.0, clean=40.0), row("geomprompt", missing=28.1, clean=28.1),
        row("auto", missing=28.0, clean=40.0), row("rgb_only", missing=31.7, clean=31.7),
    ]}  # fmt: skip
    lines = alternatives_summary(result)
    assert lines[0] == (
        "missing depth: best RGB-only model 31.7; GeomPrompt 28.1 (-3.6), auto 28.0 (-3.7); "
        "GeomPrompt loses to RGB-only model (+3.6)"
    )
    assert lines[1].startswith("clean depth: best sensor depth 40.0; GeomPrompt 28.1 (-11.9)")
    assert "loses to sensor depth (+11.9), auto (+11.9), RGB-only model (+3.6)" in lines[1]


def test_hold_keeps_the_last_good_frame_of_its_sequence():
    # sabotage: the held depth not reset at a new sequence -> frame 4 holds frame 1's depth
    d = [np.full((2, 3), v, np.uint8) for v in (10, 20, 30, 40, 50, 60)]
    depths = [d[0], d[1], None, d[3], d[4], d[5]]
    ok = [True, True, False, False, False, True]
    held = held_depths(depths, ok, [0, 0, 0, 0, 1, 1])
    assert held[0] is d[0] and held[1] is d[1]
    assert held[2] is d[1] and held[3] is d[1]  # dropped, then degraded: frame 1 is held
    assert held[4] is None  # a new sequence without a good frame yet: nothing to hold
    assert held[5] is d[5]
    with pytest.raises(ValueError):
        held_depths(depths, ok[:2], [0] * 6)


def test_only_a_depth_judged_usable_is_held():
    from geomprompt.evaluation.alternatives.hold import judged_ok
    from geomprompt.routing.health import DepthHealth

    verdicts = ["usable", "degraded", "missing", "usable"]
    health = [DepthHealth(v, "clean" if v == "usable" else "noise", 0.5, "") for v in verdicts]
    assert judged_ok(health) == [True, False, False, True]


def test_hold_row_is_fed_the_held_depths(root, tmp_path):
    # sabotage: the hold row fed the streamed depths -> it equals the sensor row
    from geomprompt.data import RGBDDataset
    from geomprompt.evaluation.alternatives.compute import (
        ExtraModels,
        sensor_cms,
        sequences_column,
        stream_options,
    )
    from geomprompt.evaluation.routed.routes import load_routing
    from geomprompt.evaluation.routed.sequences import (
        read_sequences,
        sequence_frames,
        sequence_stream,
    )
    from geomprompt.routing.router import load_router
    from geomprompt.routing.scoring import health_of_frames

    cfg = _cfg(root, tmp_path, max_images=None, sequences=str(root / "seqs"))
    mods, router = load_routing(cfg), load_router(None)
    sums, n = sequences_column(cfg, mods, ExtraModels(None, None), router)
    seqs = str(root / "seqs")
    frames = sequence_frames(read_sequences(seqs), "test", seqs)
    stream = sequence_stream(stream_options(cfg), mods, seqs, frames)
    # per frame, the latest depth of its sequence judged usable (searched backwards), else none
    verdicts = [h.verdict for h in health_of_frames(stream, router.estimators["stats"])]
    seq = [k for k, _ in frames]
    held = []
    for i in range(len(frames)):
        good = [j for j in range(i, -1, -1) if seq[j] == seq[i] and verdicts[j] == "usable"
                and stream.depths[j] is not None]  # fmt: skip
        held.append(stream.depths[good[0]] if good else None)
    assert n == len(frames) and any(
        h is not None and d is not h for h, d in zip(held, stream.depths)
    )  # some frame holds an earlier frame's depth
    want = sensor_cms(RGBDDataset(seqs, "test"), mods.segmenter, mods.protocol, stream.indices,
                      held, device="cpu")  # fmt: skip
    assert np.array_equal(sums["hold"], want.sum(0))
    assert not np.array_equal(sums["hold"], sums["sensor"])


def test_segmenter_runs_must_be_what_their_flags_say(root, tmp_path):
    # sabotage: the modality_dropout check dropped -> the plain model passes as a dropout model
    cases = [
        ({"dropout_checkpoint": str(root / "seg")}, "--dropout-checkpoint", "without modality"),
        ({"dropout_checkpoint": str(root / "rgb")}, "--dropout-checkpoint", "RGB-only"),
        ({"rgb_only_checkpoint": str(root / "drop")}, "--rgb-only-checkpoint", "trained on depth"),
        ({"rgb_only_checkpoint": str(root / "prompt")}, "--rgb-only-checkpoint", "not a segmenter"),
        ({"dropout_checkpoint": str(tmp_path / "nope")}, "--dropout-checkpoint", "does not exist"),
    ]
    for kw, flag, words in cases:
        with pytest.raises((ValueError, FileNotFoundError)) as err:
            start_alternatives(_cfg(root, tmp_path / "out", **kw))
        assert str(err.value).startswith(flag) and words in str(err.value), str(err.value)
    start_alternatives(_cfg(root, tmp_path / "out", dropout_checkpoint=str(root / "drop"),
                            rgb_only_checkpoint=str(root / "rgb")))  # fmt: skip
    with pytest.raises(ValueError, match="--corruptions"):
        _cfg(root, tmp_path, corruptions=["fog"]).check()
    with pytest.raises(ValueError, match="--severity"):
        _cfg(root, tmp_path, severity=1.5).check()


def test_cli_missing_checkpoint_exits_2(root, tmp_path, capsys):
    # sabotage: the existence check of the required checkpoints dropped -> a traceback
    args = ["alternatives", "--data", str(root / "seqs"), "--segmenter", "dformer_tiny",
            "--segmenter-checkpoint", str(root / "seg"), "--prompt-checkpoint",
            str(root / "prompt"), "--recovery-checkpoint", str(tmp_path / "missing"),
            "--no-progress", "--device", "cpu", "--out", str(tmp_path / "out")]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [x for x in err.splitlines() if ": error: " in x]
    assert len(lines) == 1 and "--recovery-checkpoint" in lines[0] and "does not exist" in lines[0]
    assert "expected a `geomprompt train --method recovery` run" in lines[0]
    assert not (tmp_path / "out").exists()

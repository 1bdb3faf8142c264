"""``synth --sequences`` (camera paths with depth failures on the stream), ``stream-eval
--sequences`` (per-kind routing, frame by frame vs with hysteresis) and the depth encoding a
trained segmenter's checkpoint records."""

from __future__ import annotations

import json
import math
from functools import partial

import cv2
import numpy as np
import pytest
import torch

from geomprompt.cli import main
from geomprompt.corruptions import corrupt
from geomprompt.data.synth.failures import HOLE_KINDS, draw_depth_states, sensor_depth_mm
from geomprompt.data.synth.render import depth_to_uint8
from geomprompt.data.synth.sequences import SequenceOptions, generate_sequences
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.routing.health import KINDS
from geomprompt.routing.policy import RoutePolicy, RouteSmoother
from geomprompt.routing.router import Router

# seed 95: the test split has clean, dropped and quantize frames, and seq003 ends dropped
N, F, SIZE, SEED = 5, 8, (48, 64), 95
TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64}


def _error_line(capsys):
    """The one error line of a command (the CLI adds a hint line after it), no traceback."""
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [x for x in err.splitlines() if ": error: " in x]
    assert len(lines) == 1
    return lines[0]


def _png(path):
    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


@pytest.fixture(scope="module")
def seqs(tmp_path_factory):
    root = tmp_path_factory.mktemp("seqs") / "a"
    generate_sequences(root, SequenceOptions(N, F, SIZE, SEED))
    return root


@pytest.fixture(scope="module")
def meta(seqs):
    return json.loads((seqs / "sequences.json").read_text())


def _frames(meta):
    return [f for s in meta["sequences"] for f in s["frames"]]


# --------------------------------------------------------------------------- the folder
def test_folder_matches_the_contract(seqs, meta):
    # sabotage: a DepthSensor file for dropped frames too -> the dropped frame has one
    assert meta["format"] == "geomprompt-sequences/1"
    assert (meta["height"], meta["width"]) == SIZE and meta["fps"] == 10.0
    assert set(meta["camera"]) == {"fx", "fy", "cx", "cy"} and len(meta["classes"]) == 12
    names = [s["name"] for s in meta["sequences"]]
    assert names == [f"seq{k:03d}" for k in range(N)]
    n_test = math.ceil(N / 4)
    assert [s["split"] for s in meta["sequences"]] == ["train"] * (N - n_test) + ["test"] * n_test
    for split in ("train", "test"):
        listed = (seqs / f"{split}.txt").read_text().split()
        want = [f"RGB/{f['stem']}.jpg" for s in meta["sequences"] if s["split"] == split
                for f in s["frames"]]  # fmt: skip
        assert listed == want
    states = set()
    for s in meta["sequences"]:
        assert [f["stem"] for f in s["frames"]] == [f"{s['name']}_{i:05d}" for i in range(F)]
        for f in s["frames"]:
            stem, state = f["stem"], f["depth"]["state"]
            states.add(state)
            for sub, ext in (("RGB", "jpg"), ("Depth", "png"), ("labels", "png")):
                assert (seqs / sub / f"{stem}.{ext}").is_file()
            metric = _png(seqs / "DepthMetric" / f"{stem}.png")
            assert metric.dtype == np.uint16 and metric.shape == SIZE
            assert (seqs / "DepthSensor" / f"{stem}.png").is_file() == (state != "dropped")
            if state == "degraded":
                assert f["depth"]["kind"] in KINDS and 0.1 <= f["depth"]["severity"] <= 1.0
                assert isinstance(f["depth"]["seed"], int)
    assert states == {"ok", "dropped", "degraded"}


def test_stamps_are_monotonic_at_fps(meta):
    # sabotage: t = 2 * i / fps -> steps of 200 ms at 10 fps
    for s in meta["sequences"]:
        steps = np.diff([f["stamp_ns"] for f in s["frames"]])
        assert np.all(steps == round(1e9 / meta["fps"]))


def test_same_seed_same_files_other_seed_other_files(tmp_path, seqs):
    # sabotage: the sequence generator ignores the seed -> seed 7 writes the same files
    opts = SequenceOptions(1, 4, SIZE, SEED)
    generate_sequences(tmp_path / "b", opts)
    generate_sequences(tmp_path / "c", SequenceOptions(1, 4, SIZE, SEED + 1))
    for sub in ("RGB", "Depth", "DepthMetric", "labels"):
        stem = "seq000_00003"
        ext = "jpg" if sub == "RGB" else "png"
        same = (tmp_path / "b" / sub / f"{stem}.{ext}").read_bytes()
        assert same == (seqs / sub / f"{stem}.{ext}").read_bytes()
        assert same != (tmp_path / "c" / sub / f"{stem}.{ext}").read_bytes()
    b = json.loads((tmp_path / "b" / "sequences.json").read_text())["sequences"][0]["frames"]
    c = json.loads((tmp_path / "c" / "sequences.json").read_text())["sequences"][0]["frames"]
    a = json.loads((seqs / "sequences.json").read_text())["sequences"][0]["frames"][:4]
    assert b == a and c != b


def test_metric_depth_is_the_8bit_depth_in_millimetres(seqs, meta):
    # sabotage: DepthMetric in centimetres -> the room's depth is out of range
    for f in _frames(meta)[::7]:
        metric = _png(seqs / "DepthMetric" / f"{f['stem']}.png")
        depth = _png(seqs / "Depth" / f"{f['stem']}.png")
        assert 200 <= metric.min() and metric.max() <= 12000  # a room, in mm
        assert np.abs(depth_to_uint8(metric.astype(np.float64)).astype(int) - depth).max() <= 1


def test_sensor_depth_is_the_corrupted_map_in_millimetres(seqs, meta):
    # sabotage: corrupt() given seed + 1 in the writer -> another dropout pattern
    checked = set()
    for f in _frames(meta):
        d = f["depth"]
        stem = f["stem"]
        metric = _png(seqs / "DepthMetric" / f"{stem}.png")
        if d["state"] == "ok":
            assert np.array_equal(_png(seqs / "DepthSensor" / f"{stem}.png"), metric)
        if d["state"] != "degraded":
            continue
        sensor = _png(seqs / "DepthSensor" / f"{stem}.png")
        degraded = corrupt(_png(seqs / "Depth" / f"{stem}.png"), d["kind"], d["severity"],
                           d["seed"])  # fmt: skip
        lo, hi = float(metric.min()), float(metric.max())
        want = np.round(lo + degraded / 255.0 * (hi - lo))
        holes = (degraded == 0) if d["kind"] in HOLE_KINDS else np.zeros_like(degraded, bool)
        assert np.all(sensor[holes] == 0)
        assert np.abs(sensor[~holes].astype(float) - want[~holes]).max() <= 1
        assert np.array_equal(sensor, sensor_depth_mm(metric, degraded, d["kind"]))
        checked.add(d["kind"])
    assert checked & set(HOLE_KINDS) and len(checked) >= 2


def test_camera_moves_smoothly(seqs, meta):
    # sabotage: the camera of t = 0 in every frame -> first and last frames are the same
    for s in meta["sequences"]:
        d = [_png(seqs / "DepthMetric" / f"{f['stem']}.png").astype(float) for f in s["frames"]]
        step = max(np.mean(np.abs(a - b)) for a, b in zip(d, d[1:]))
        assert np.mean(np.abs(d[-1] - d[0])) > 2 * step and step < 150  # mm


def _runs(states, wanted):
    runs, start = [], None
    for i, s in enumerate([*states, None]):
        inside = s is not None and wanted(s)
        if inside and start is None:
            start = i
        elif not inside and start is not None:
            runs.append((start, i))
            start = None
    return runs


def test_failures_come_in_bursts_and_episodes():
    # sabotage: a severity drawn per frame -> the drift exceeds 0.1 per frame
    states = draw_depth_states(np.random.default_rng(0), 3000)
    assert states[0]["state"] == "ok"
    drops = _runs(states, lambda s: s["state"] == "dropped")
    episodes = _runs(states, lambda s: s["state"] == "degraded")
    assert np.mean([b - a for a, b in drops]) > 2 and len(drops) > 20
    for a, b in drops + episodes:  # clean frames before and after each event
        assert states[a - 1]["state"] == "ok" and (b == len(states) or states[b]["state"] == "ok")
    kinds = set()
    for a, b in episodes:
        ep = states[a:b]
        assert len({s["kind"] for s in ep}) == 1
        kinds.add(ep[0]["kind"])
        sev = np.array([s["severity"] for s in ep])
        if b < len(states):
            assert b - a >= 3
        assert np.all(np.abs(np.diff(sev)) <= 0.1) and sev.min() >= 0.1 and sev.max() <= 1
    assert len(kinds) == 7
    shares = {k: np.mean([s["state"] == k for s in states]) for k in ("ok", "dropped")}
    assert 0.3 < shares["ok"] < 0.7 and 0.05 < shares["dropped"] < 0.25


def test_synth_sequences_flags(tmp_path, capsys):
    # sabotage: --frames 1 accepted -> no one-line error, exit 0
    for args, words in ((["--sequences", "0"], "--sequences 0"), (["--sequences", "2", "--frames",
                         "1"], "--frames 1"), (["--sequences", "1", "--fps", "0"], "--fps 0")):  # fmt: skip
        assert main(["synth", *args, "--size", "16x16", "--out", str(tmp_path / "x")]) == 2
        assert words in _error_line(capsys)
    out = tmp_path / "y"
    assert main(["synth", "--sequences", "1", "--frames", "2", "--size", "16x16",
                 "--out", str(out)]) == 0  # fmt: skip
    assert "1 sequences of 2 frames" in capsys.readouterr().out
    assert sorted(p.name for p in (out / "recordings").iterdir()) == ["seq000.bag", "seq000.mcap"]
    assert main(["synth", "--sequences", "1", "--frames", "2", "--out", str(out)]) == 2
    (out / "DepthSensor" / "stale.png").write_bytes(b"x")
    assert main(["synth", "--sequences", "1", "--frames", "3", "--size", "16x16", "--force",
                 "--out", str(out)]) == 0  # fmt: skip
    assert not (out / "DepthSensor" / "stale.png").exists()
    assert len(list((out / "DepthMetric").iterdir())) == 3


# ------------------------------------------------------------------------------ stream-eval
@pytest.fixture(scope="module")
def models(tmp_path_factory):
    """GeomPrompt, Recovery and a random DFormer-tiny with its layer scales at 1 and a zero-mean
    classifier (seed 2), so that its labels vary over the image and with the depth it is given
    (the test that needs it checks it)."""
    root = tmp_path_factory.mktemp("seq_models")
    torch.manual_seed(2)  # a module fixture is made before the autouse seed of its test
    meta = {"segmenter": "dformer_tiny"}
    save_pretrained(
        create_model("geomprompt_vits16", **TINY), root / "prompt", method="geomprompt", **meta
    )
    save_pretrained(
        create_model("geomprompt_recovery_vits16", **TINY), root / "rec", method="recovery", **meta
    )
    torch.manual_seed(2)  # the segmenter's draws do not depend on how the modules above init
    seg = create_model("dformer_tiny", num_classes=12)
    with torch.no_grad():
        for name, p in seg.named_parameters():
            if "layer_scale" in name:
                p.fill_(1.0)
        w = seg.decode_head.conv_seg.weight
        w.sub_(w.mean(1, keepdim=True))
    save_pretrained(seg, root / "seg")
    always = Router.default()
    always.policies["stats"] = RoutePolicy(dict.fromkeys(KINDS, (-0.01, 1.01)))
    always.save(root / "recovery_router")
    return root


def _eval(seqs, models, out, *extra):
    args = ["stream-eval", "--sequences", str(seqs), "--segmenter", "dformer_tiny",
            "--segmenter-checkpoint", str(models / "seg"), "--prompt-checkpoint",
            str(models / "prompt"), "--recovery-checkpoint", str(models / "rec"),
            "--protocol", "single", "--no-progress", "--device", "cpu", "--out", str(out),
            *extra]  # fmt: skip
    assert main(args) == 0
    return json.loads((out / "stream.json").read_text())


@pytest.fixture(scope="module")
def evaluated(seqs, models, tmp_path_factory):
    out = tmp_path_factory.mktemp("seq_eval")
    return _eval(seqs, models, out), out


def test_stream_eval_table_per_kind(evaluated, meta):
    # sabotage: degraded frames grouped as one row "degraded" -> the dropout row is missing
    res, out = evaluated
    test = [f for s in meta["sequences"] if s["split"] == "test" for f in s["frames"]]
    groups = [{"ok": "clean"}.get(f["depth"]["state"], f["depth"].get("kind", "dropped"))
              for f in test]  # fmt: skip
    assert res["frames"] == len(test) == 2 * F
    counts = {g: groups.count(g) for g in set(groups)}
    assert {k: v["frames"] for k, v in res["kinds"].items()} == {**counts, "all": len(test)}
    assert [d["stem"] for d in res["frames_detail"]] == [f["stem"] for f in test]
    text = (out / "stream.md").read_text()
    for row in res["kinds"]:
        assert f"| {row} | {res['kinds'][row]['frames']} |" in text
    assert "auto + hysteresis" in text and "switches hysteresis" in text


def test_stream_eval_known_relations(evaluated):
    # sabotage: the oracle's routes taken from the policy -> a frame's oracle is not its best
    res, _ = evaluated
    drop = res["kinds"]["dropped"]["miou"]
    # no depth: the router sends dropped frames to GeomPrompt at once, with or without hysteresis
    assert drop["auto"] == drop["auto-hysteresis"] == drop["always-geomprompt"]
    for d in res["frames_detail"]:  # the oracle's route is the best of the frame
        assert d["miou"][d["oracle"]] >= max(d["miou"].values()) - 0.011


def test_each_frame_gets_the_depth_its_stream_carried(seqs, models, meta, tmp_path):
    # sabotage: dropped frames given their clean depth -> the sensor route sees geometry
    from geomprompt.data import RGBDDataset
    from geomprompt.evaluation.routed.config import StreamEvalConfig
    from geomprompt.evaluation.routed.routes import load_routing, run_routes
    from geomprompt.evaluation.routed.sequences import sequence_frames, sequence_stream
    from geomprompt.routing.stream import Condition

    cfg = StreamEvalConfig(sequences=str(seqs), segmenter="dformer_tiny",
                           segmenter_checkpoint=str(models / "seg"),
                           prompt_checkpoint=str(models / "prompt"),
                           recovery_checkpoint=str(models / "rec"), protocol="single",
                           device="cpu", progress=False, out=str(tmp_path))  # fmt: skip
    mods = load_routing(cfg)
    frames = sequence_frames(meta, "test", str(seqs))
    stream = sequence_stream(cfg, mods, str(seqs), frames)
    dropped = []
    for i, (_, f) in enumerate(frames):
        d, clean = f["depth"], _png(seqs / "Depth" / f"{f['stem']}.png")
        if d["state"] == "dropped":
            dropped.append(i)
            assert stream.depths[i] is None and stream.conditions[i] == Condition("missing", 1.0)
        elif d["state"] == "degraded":
            want = corrupt(clean, d["kind"], d["severity"], d["seed"])
            assert np.array_equal(stream.depths[i], want)
            assert stream.conditions[i] == Condition(d["kind"], d["severity"])
        else:
            assert np.array_equal(stream.depths[i], clean)
    data = RGBDDataset(seqs, "test")
    images = [data.names.index(frames[i][1]["stem"]) for i in dropped]
    run = partial(run_routes, data, mods.segmenter, mods.prompt, mods.recovery, mods.protocol,
                  images=images, device="cpu", progress=False)  # fmt: skip
    zeros = run(conditions=[Condition("missing", 1.0)] * len(images))
    clean = run(conditions=[Condition("clean")] * len(images))
    assert np.array_equal(stream.cms[dropped], zeros.cms)  # every route as with no depth
    assert not np.array_equal(zeros.cms[:, 0], clean.cms[:, 0])  # the segmenter sees depth


def test_stream_eval_hysteresis_and_switches(evaluated):
    # sabotage: one smoother over all sequences (not reset at a sequence's start)
    res, _ = evaluated
    detail = res["frames_detail"]
    smoother = RouteSmoother(res["smoothing"]["to_safer"], res["smoothing"]["to_riskier"])
    switches = {"auto": 0, "auto-hysteresis": 0}
    for i, d in enumerate(detail):
        new = i == 0 or detail[i - 1]["sequence"] != d["sequence"]
        if new:
            smoother.reset()
        decisive = d["health"]["estimator"] == "input" and d["health"]["verdict"] == "missing"
        assert smoother.update(d["route"], decisive) == d["route_hysteresis"]
        if not new:
            switches["auto"] += d["route"] != detail[i - 1]["route"]
            switches["auto-hysteresis"] += (
                d["route_hysteresis"] != detail[i - 1]["route_hysteresis"]
            )
    assert res["kinds"]["all"]["switches"] == switches
    assert switches["auto-hysteresis"] <= switches["auto"]
    # the first sequence ends away from the sensor, the second starts on it: the reset matters
    assert detail[F - 1]["route_hysteresis"] != "sensor" and detail[F]["route"] == "sensor"


def test_stream_eval_with_an_always_recovery_router(seqs, models, tmp_path):
    # sabotage: auto scored on the oracle's routes -> auto differs from always-Recovery
    res = _eval(seqs, models, tmp_path / "r", "--router", str(models / "recovery_router"),
                "--max-images", "4")  # fmt: skip
    for row in res["kinds"].values():
        m = row["miou"]
        assert m["auto"] == m["auto-hysteresis"] == m["always-recovery"]
        assert row["switches"] == {"auto": 0, "auto-hysteresis": 0}
    for d in res["frames_detail"]:  # the oracle is still each frame's best route
        assert (
            d["route"] == "recovery" and d["miou"][d["oracle"]] >= max(d["miou"].values()) - 0.011
        )


def test_stream_eval_sequences_bad_input(seqs, models, tmp_path, capsys):
    # sabotage: --data accepted next to --sequences -> exit 0 on the dataset
    base = ["stream-eval", "--segmenter", "dformer_tiny", "--segmenter-checkpoint",
            str(models / "seg"), "--prompt-checkpoint", str(models / "prompt"),
            "--recovery-checkpoint", str(models / "rec"), "--out", str(tmp_path / "o")]  # fmt: skip
    empty = tmp_path / "empty"  # beside --out: an output never lies inside an input
    empty.mkdir()
    for extra, words in ((["--sequences", str(empty)], "no sequences.json"),
                         (["--sequences", str(seqs), "--data", str(seqs)], "give one"),
                         ([], "--data is required")):  # fmt: skip
        assert main([*base, *extra]) == 2
        assert words in _error_line(capsys)


# ---------------------------------------------------------------------- depth encoding
def test_trained_segmenter_records_its_depth_encoding(seqs, tmp_path):
    # sabotage: the line in SegmenterTask.metadata removed -> no depth_encoding
    import geomprompt as gp

    gp.train_segmenter(seqs, "dformer_tiny", tmp_path / "seg", epochs=1, lr=1e-3, crop="48x64",
                       batch_size=16, effective_batch=16, workers=0, device="cpu")  # fmt: skip
    config = json.loads((tmp_path / "seg" / "last" / "config.json").read_text())
    assert config["depth_encoding"] == "minmax8"

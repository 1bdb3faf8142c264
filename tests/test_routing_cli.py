"""Routing with (tiny, random) models: ``Pipeline(route=...)``, ``predict --route`` on images
and on a video with a depth dropout burst, ``eval --depth-source auto``, ``fit-router`` and
``stream-eval`` end to end, and the health check's latency."""

from __future__ import annotations

import json
from functools import partial

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from geomprompt.cli import main
from geomprompt.data.synth.render import depth_to_uint8
from geomprompt.data.synth.writer import render_item
from geomprompt.models import create_model
from geomprompt.models.io import save_pretrained
from geomprompt.predict import Pipeline
from geomprompt.routing.health import KINDS
from geomprompt.routing.policy import RoutePolicy
from geomprompt.routing.router import Router, load_router
from geomprompt.routing.stream import draw_conditions
from helpers import write_tiny_dataset

TINY = {"encoder": "vit_tiny_patch16_224", "image_size": 64}


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    root = tmp_path_factory.mktemp("routing")
    meta = {"segmenter": "dformer_tiny"}
    save_pretrained(
        create_model("geomprompt_vits16", **TINY), root / "prompt", method="geomprompt", **meta
    )
    save_pretrained(
        create_model("geomprompt_recovery_vits16", **TINY), root / "rec", method="recovery", **meta
    )
    save_pretrained(create_model("dformer_tiny", num_classes=4), root / "seg")
    write_tiny_dataset(root / "data", n_train=6, n_test=3, size=(64, 64))
    return root


@pytest.fixture(scope="module")
def mods(ckpt):
    """The frozen segmenter, GeomPrompt and Recovery, loaded once."""
    pipe = Pipeline.from_checkpoints(
        segmenter="dformer_tiny",
        segmenter_checkpoint=ckpt / "seg",
        prompt_checkpoint=ckpt / "prompt",
        recovery_checkpoint=ckpt / "rec",
        device="cpu",
    )
    return {"segmenter": pipe.segmenter, "prompt": pipe.prompt, "recovery": pipe.recovery}


def _pipe(mods, **kw):
    return Pipeline(**{**mods, **kw.pop("modules", {})}, device="cpu", **kw)


def _rgb(seed=0):
    return render_item(0, "test", seed, (64, 64)).rgb


def make_depth(size=(64, 64), seed=0):
    """The generator's depth of scene ``seed``, 8-bit."""
    return depth_to_uint8(render_item(0, "test", seed, size).depth)


def _flags(ckpt):
    return [
        "--segmenter", "dformer_tiny", "--segmenter-checkpoint", str(ckpt / "seg"),
        "--prompt-checkpoint", str(ckpt / "prompt"), "--recovery-checkpoint", str(ckpt / "rec"),
    ]  # fmt: skip


def _everything_to(route: str) -> Router:
    t = {"sensor": (1.01, 1.01), "recovery": (-0.01, 1.01), "geomprompt": (-0.01, -0.01)}[route]
    r = Router.default()
    r.policies["stats"] = RoutePolicy(dict.fromkeys(KINDS, t))
    return r


# ------------------------------------------------------------------------------ Pipeline
def test_pipeline_auto_returns_route_and_health_and_never_raises(mods):
    # sabotage: route_frame without its zero-depth fallback raised on --route auto without depth
    # when GeomPrompt was not loaded
    pipe = _pipe(mods, route="auto")
    clean = make_depth()
    res = pipe(_rgb(), clean)
    assert res.route == "sensor" and res.depth_source == "depth"
    assert res.health["health"]["verdict"] in ("usable", "degraded")
    assert "expected_miou" in res.health
    assert res.summary()["route"] == "sensor" and "health" in res.summary()["routing"]
    for bad in (None, np.full((64, 64), np.nan), np.zeros((64, 64), np.uint8),
                np.full((64, 64), 40, np.uint8), clean.astype(np.uint16) * 10, clean[::2, ::2],
                clean[:, :30]):  # fmt: skip
        res = pipe(_rgb(), bad)
        assert res.route in ("recovery", "geomprompt") and res.health["health"]["reason"]
        assert res.labels.shape == (64, 64)
    assert pipe(_rgb(), None).route == "geomprompt"
    no_prompt = _pipe(mods, route="auto", modules={"prompt": None})
    res = no_prompt(_rgb(), None)
    assert res.route == "recovery" and "all-zero" in res.health["health"]["reason"]


def test_forced_route_needs_its_checkpoint(mods):
    # sabotage: dropping the recovery check in check_route -> a late AttributeError instead
    with pytest.raises(ValueError, match="--recovery-checkpoint"):
        _pipe(mods, route="recovery", modules={"recovery": None})
    with pytest.raises(ValueError, match="--prompt-checkpoint"):
        _pipe(mods, route="geomprompt", modules={"prompt": None})
    pipe = _pipe(mods, route="recovery")
    res = pipe(_rgb(), make_depth())
    assert res.route == "recovery" and res.depth_source == "recovery"
    with pytest.raises(ValueError, match="--depth"):
        _pipe(mods, route="sensor")(_rgb(), None)


def test_auto_route_gives_the_routes_own_output(mods):
    # sabotage: feeding the sensor route a flipped depth map changed its logits
    d = make_depth(seed=4)
    sensor = _pipe(mods, route="auto", router=_everything_to("sensor"))(_rgb(1), d)
    plain = _pipe(mods, trust_depth=True)(_rgb(1), d)
    assert sensor.route == "sensor" and torch.equal(sensor.logits, plain.logits)
    rec = _pipe(mods, route="auto", router=_everything_to("recovery"))(_rgb(1), d)
    assert torch.equal(rec.logits, _pipe(mods)(_rgb(1), d).logits)
    gp = _pipe(mods, route="auto", router=_everything_to("geomprompt"))(_rgb(1), d)
    assert torch.equal(gp.logits, _pipe(mods)(_rgb(1)).logits)


# ------------------------------------------------------------------------------- predict
def test_predict_route_errors_name_the_flag(ckpt, tmp_path, capsys):
    # sabotage: dropping PredictConfig's --router check let the last run start (exit 0)
    img = tmp_path / "a.png"
    Image.fromarray(_rgb()).save(img)
    base = ["predict", "--segmenter", "dformer_tiny", "--segmenter-checkpoint", str(ckpt / "seg")]
    assert main([*base, "--route", "recovery", str(img), "--out", str(tmp_path / "o")]) == 2
    assert "--recovery-checkpoint" in capsys.readouterr().err
    assert main([*base, "--route", "auto", str(img), "--out", str(tmp_path / "o")]) == 2
    assert "--prompt-checkpoint and/or --recovery-checkpoint" in capsys.readouterr().err
    args = [*base, "--prompt-checkpoint", str(ckpt / "prompt"), "--router", "r", str(img)]
    assert main([*args, "--out", str(tmp_path / "o")]) == 2
    assert "--route auto" in capsys.readouterr().err


def test_predict_video_switches_at_a_dropout_burst(ckpt, tmp_path):
    # sabotage: RouteSmoother(to_riskier=8) came back 7 frames after the burst and failed here;
    # decisive = False switched a frame late; to_riskier = 5 came back 4 frames after
    frames, start, end = 16, 6, 10  # depth all zero on frames 6..9
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 5, (64, 64))
    depth_dir = tmp_path / "depth"
    depth_dir.mkdir()
    for i in range(frames):
        writer.write(np.ascontiguousarray(_rgb(i)[..., ::-1]))
        d = make_depth(seed=i) if not start <= i < end else np.zeros((64, 64), np.uint8)
        Image.fromarray(d).save(depth_dir / f"{i:04d}.png")
    writer.release()
    out = tmp_path / "out"
    args = ["predict", *_flags(ckpt), "--route", "auto", str(video), "--depth", str(depth_dir)]
    assert main([*args, "--out", str(out), "--device", "cpu"]) == 0
    record = json.loads((out / "clip.json").read_text())
    routes = [f["route"] for f in record["frames"]]
    assert len(routes) == frames and all("health" in f["routing"] for f in record["frames"])
    first = next(i for i in range(start, frames) if routes[i] == "geomprompt")
    back = next(i for i in range(end, frames) if routes[i] != "geomprompt")
    # no depth at all: at once; back on the third frame with depth (the default hysteresis)
    assert first == start and back == end + 2, routes
    assert all(r == "geomprompt" for r in routes[first:end])
    overlay = np.asarray(Image.open(record["frames"][0]["overlay"]))
    assert overlay.shape[0] == 64 + 28  # the route banner


# ---------------------------------------------------------------------------------- eval
def test_eval_auto_source_takes_the_chosen_route(ckpt, mods):
    # sabotage: AutoDepthSource.forward always using GeomPrompt made the sensor logits differ
    from geomprompt.data import RGBDDataset
    from geomprompt.data.transforms import to_tensors
    from geomprompt.evaluation.depth_sources import DepthSource, build_depth_source
    from geomprompt.evaluation.evaluate import evaluate

    raw = RGBDDataset(ckpt / "data", "test")[0]
    item = to_tensors(raw)
    rgb, d = item["rgb"][None], item["depth"][None]
    refs = {
        "sensor": DepthSource("gt", mods["segmenter"]),
        "recovery": DepthSource("recovery", mods["segmenter"], prompt=mods["recovery"]),
        "geomprompt": DepthSource("geomprompt", mods["segmenter"], prompt=mods["prompt"]),
    }
    for route, ref in refs.items():
        auto = build_depth_source(
            "auto", mods["segmenter"], prompt_checkpoint=ckpt / "prompt",
            recovery_checkpoint=ckpt / "rec", router=_everything_to(route),
        )  # fmt: skip
        frame = auto.frame(raw)
        outs = []
        for forward in (partial(auto.forward, route=frame.route), ref.forward):
            torch.manual_seed(0)
            outs.append(forward(rgb, d))
        assert frame.route == route and torch.equal(*outs), route
        with pytest.raises(ValueError, match="pass the route"):
            auto.forward(rgb, d)  # no route kept between calls

    common = dict(data=str(ckpt / "data"), segmenter="dformer_tiny",
                  segmenter_checkpoint=ckpt / "seg", protocol="single", device="cpu",
                  progress=False)  # fmt: skip
    mods = dict(prompt_checkpoint=ckpt / "prompt", recovery_checkpoint=ckpt / "rec")
    gt = evaluate(depth_source="gt", **common)
    gp = evaluate(depth_source="geomprompt", prompt_checkpoint=ckpt / "prompt", **common)
    for route, ref in (("sensor", gt), ("geomprompt", gp)):  # through evaluate()
        auto = evaluate(depth_source="auto", router=_everything_to(route), **mods, **common)
        assert auto["routes"][route] == auto["num_images"] == 3
        assert auto["miou"] == pytest.approx(ref["miou"])
    mixed = evaluate(depth_source="auto", corruption="stream", **mods, **common)
    assert sum(mixed["routes"].values()) == 3 and mixed["corruption"] == "stream"


# --------------------------------------------------------------------- fit and stream-eval
def test_fit_router_then_stream_eval(ckpt, tmp_path):
    # sabotage: counting only the first frame in the routing confusion broke its total (with
    # random weights every route segments alike here: tests/test_routing_known.py tells them
    # apart with stand-ins whose answers are known)
    data = str(ckpt / "data")
    fit = ["fit-router", "--data", data, *_flags(ckpt), "--protocol", "single", "--val-split",
           "test", "--passes", "2", "--burst", "3", "--head-maps", "6", "--head-per-map", "9",
           "--head-steps", "40", "--no-progress", "--device", "cpu", "--out",
           str(tmp_path / "router")]  # fmt: skip
    assert main(fit) == 0
    router = load_router(tmp_path / "router")
    assert set(router.estimators) == {"stats", "head"}
    fitted = json.loads((tmp_path / "router" / "fit.json").read_text())
    assert fitted["frames"] == 6 and "always-sensor" in fitted["validation_miou"]
    # the validation stream is the one of --burst 3 (truth = the rows of the kind confusion)
    truth = [c.kind for c in draw_conditions(6, 0, 3.0)]
    want = [truth.count(k) for k in KINDS]
    for name in ("stats", "head"):
        assert [sum(r) for r in fitted["health"][name]["confusion_kinds"]] == want, name
    stream = ["stream-eval", "--data", data, *_flags(ckpt), "--router", str(tmp_path / "router"),
              "--protocol", "single", "--passes", "2", "--burst", "3", "--latency-size", "64x64",
              "--no-progress", "--device", "cpu", "--out", str(tmp_path / "stream")]  # fmt: skip
    assert main(stream) == 0
    res = json.loads((tmp_path / "stream" / "stream.json").read_text())
    assert {"always-sensor", "always-recovery", "always-geomprompt", "auto", "oracle",
            "auto-hysteresis"} <= set(res["miou"])  # fmt: skip
    assert sum(map(sum, res["routing_confusion"])) == res["frames"] == 6
    assert [sum(r) for r in res["health"]["head"]["confusion_kinds"]] == want
    assert len(res["frames_detail"]) == 6 and (tmp_path / "stream" / "stream.png").is_file()
    assert "oracle" in (tmp_path / "stream" / "stream.md").read_text()
    lat = res["latency"]  # the checkpoint's GeomPrompt and the paper's ViT-S/16, at 64x64
    assert set(lat) == {"checkpoint_geomprompt", "paper_geomprompt"}
    for key, row in lat.items():
        assert row["size"] == [64, 64] and row["geomprompt_ms"] > 0, key
        assert row["ratio"] == pytest.approx(
            row["health_check_ms"] / row["geomprompt_ms"], rel=1e-3
        )
    assert "| paper ViT-S/16:" in (tmp_path / "stream" / "stream.md").read_text()
    # the same stream (test split twice, burst 3, seed 0) as the fit's validation stream: the
    # same fixed rows and oracle, and each fitted policy routes it as it did when it was fitted
    for key in ("always-sensor", "always-recovery", "always-geomprompt", "auto-stats",
                "auto-head"):  # fmt: skip
        assert res["miou"][key] == fitted["validation_miou"][key], key
    assert res["miou"]["oracle"] == fitted["oracle_miou"]
    # auto follows the policy the fit chose (a fitted one or a fixed one), as on validation
    assert res["chosen"] == fitted["chosen"] == router.chosen
    chosen_row = fitted["chosen"].replace("fitted:", "auto-")
    assert res["miou"]["auto"] == res["miou"][chosen_row] == fitted["validation_miou"]["auto"]


def test_fit_router_needs_both_modules(ckpt, tmp_path, capsys):
    # sabotage: --recovery-checkpoint not required -> a late error from the loader instead
    args = ["fit-router", "--data", str(ckpt / "data"), "--segmenter", "dformer_tiny",
            "--segmenter-checkpoint", str(ckpt / "seg"), "--prompt-checkpoint",
            str(ckpt / "prompt"), "--out", str(tmp_path / "r")]  # fmt: skip
    assert main(args) == 2
    assert "--recovery-checkpoint is required" in capsys.readouterr().err


def test_health_latency_reports_a_ratio():
    # sabotage: the ratio inverted (GeomPrompt / health) failed the last line
    from geomprompt.evaluation.routed.latency import health_latency

    prompt = create_model("geomprompt_vits16", **TINY)
    lat = health_latency((64, 64), prompt=prompt, runs=2, warmup=1)
    assert lat["health_check_ms"] > 0 and lat["geomprompt_ms"] > 0
    assert lat["ratio"] == pytest.approx(lat["health_check_ms"] / lat["geomprompt_ms"], rel=1e-3)


def test_demo_routing_step_adds_the_stream_table_and_figure(ckpt, tmp_path, monkeypatch):
    # sabotage: stream_figure returning its path without saving left no figures/stream.png
    from types import SimpleNamespace as NS

    import geomprompt.evaluation.routed.latency as bench
    from geomprompt.demo.report import _stream_section
    from geomprompt.demo.routing import stream_summary
    from geomprompt.demo.run import _routing_configs, routing_job

    lat = {"prompt_model": "m", "health_check_ms": 1.0, "geomprompt_ms": 100.0, "ratio": 0.01}
    monkeypatch.setattr(bench, "health_latency", lambda *a, **k: dict(lat))
    train = [NS(config=NS(method=m, out=str(ckpt / p))) for m, p in
             (("geomprompt", "prompt"), ("recovery", "rec"))]  # fmt: skip
    evals = [NS(config=NS(data=str(ckpt / "data"), protocol="single"))]
    demo = NS(
        of=lambda name, kind: train if kind == "train" else evals,
        segmenters={"dformer_tiny": NS(out=str(ckpt / "seg"))},
    )
    fit, stream = _routing_configs("dformer_tiny", demo, tmp_path, None, "cpu")
    job = routing_job(fit, stream)  # the demo's routing job (run by the scheduler there)
    streams, commands, timings = [job["result"]], [job["commands"]], job["timings"]
    assert (tmp_path / "runs" / "dformer_tiny" / "router" / "router.json").is_file()
    assert [c.split()[1] for c in commands[0]] == ["fit-router", "stream-eval"]
    assert "dformer_tiny/routing" in timings
    summary = stream_summary(streams[0])
    assert summary["frames"] == 3 and summary["health_cost"]["paper_geomprompt"] == 0.01
    text = "\n".join(_stream_section(tmp_path, streams, {"dformer_tiny": commands[0]}))
    assert "| auto (router) |" in text and "geomprompt stream-eval" in text
    assert (tmp_path / "figures" / "stream.png").is_file()


def test_eval_auto_on_the_stream_reproduces_stream_evals_auto_row(ckpt, tmp_path):
    # sabotage: the auto source drawing its conditions with seed + 1 changed the routes and
    # verdicts of eval's frames (stream-eval's stayed)
    data = write_tiny_dataset(tmp_path / "data", n_train=2, n_test=8, size=(64, 64), seed=4)
    common = ["--data", str(data), *_flags(ckpt), "--protocol", "single", "--seed", "3",
              "--device", "cpu", "--no-progress"]  # fmt: skip
    out = tmp_path / "eval.json"
    args = ["eval", *common, "--depth-source", "auto", "--corruption", "stream", "--out", str(out)]
    assert main(args) == 0
    assert (
        main(["stream-eval", *common, "--no-latency", "--no-figure", "--out", str(tmp_path)]) == 0
    )
    ev = json.loads(out.read_text())
    stream = json.loads((tmp_path / "stream.json").read_text())
    frames = stream["frames_detail"]
    routes = {r: sum(f["route"] == r for f in frames) for r in ev["routes"]}
    verdicts: dict[str, int] = {}
    for f in frames:
        verdicts[f["health"]["verdict"]] = verdicts.get(f["health"]["verdict"], 0) + 1
    print("stream conditions:", [f["condition"] for f in frames], "routes:", routes)
    assert ev["routes"] == routes and ev["health_verdicts"] == verdicts
    assert len({f["condition"] for f in frames}) >= 3  # a mix, not one condition throughout
    assert ev["miou"] == pytest.approx(stream["miou"]["auto"], abs=0.006)

"""Depth-failure-aware routing without models: the health verdicts of bad inputs, the
statistics' fingerprints, the learned head, the policy fit, the hysteresis, the stream's
conditions and the router file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from geomprompt.corruptions import CORRUPTIONS, corrupt, eval_rng
from geomprompt.evaluation.routed.latency import test_depth as make_depth
from geomprompt.routing.features import FEATURE_NAMES, depth_features
from geomprompt.routing.head import labelled_features, train_head
from geomprompt.routing.health import KINDS, StatsHealth, estimate_health, prepare_depth
from geomprompt.routing.policy import ROUTES, RoutePolicy, RouteSmoother, fit_policy, miou_of
from geomprompt.routing.router import Router, load_router
from geomprompt.routing.scoring import oracle_routes, policy_routes, stream_miou
from geomprompt.routing.stream import Condition, apply_condition, draw_conditions


def _maps(n: int, size=(48, 64), start: int = 0) -> list[np.ndarray]:
    return [make_depth(size, seed) for seed in range(start, start + n)]


# ------------------------------------------------------------------------- input verdicts
@pytest.mark.parametrize(
    "name, depth, verdict, words",
    [
        ("none", None, "missing", "no depth"),
        ("nan", np.full((48, 64), np.nan), "missing", "NaN"),
        ("inf", np.full((48, 64), np.inf, np.float32), "missing", "infinite"),
        ("zeros", np.zeros((48, 64), np.uint8), "missing", "all zero"),
        ("constant", np.full((48, 64), 90, np.uint8), "missing", "flat"),
        ("millimetres", (make_depth((48, 64)).astype(np.uint16) * 12), "degraded", "16-bit"),
        ("half size", make_depth((24, 32)), "degraded", "resized"),
        ("other aspect", make_depth((48, 20)), "missing", "aspect ratio"),
        ("colour", np.random.default_rng(0).integers(0, 255, (48, 64, 3), np.uint8), "missing",
         "colour"),
        ("bool", make_depth((48, 64)) > 100, "missing", "dtype bool"),
    ],
)  # fmt: skip
def test_bad_depth_is_a_verdict_with_its_reason(name, depth, verdict, words):
    # sabotage: decoding NaN depth without replacing it first -> decode_depth raises
    health, u8 = estimate_health(depth, StatsHealth(), hw=(48, 64))
    assert health.verdict == verdict, (name, health)
    assert words in health.reason, (name, health.reason)
    if u8 is not None:
        assert u8.shape == (48, 64) and u8.dtype == np.uint8


class _SaysClean:
    """An estimator that calls every map clean."""

    name = "stub"

    def predict(self, features):
        return np.eye(len(KINDS), dtype=np.float32)[0], 0.0


def test_repaired_input_is_degraded_even_when_it_looks_clean():
    # sabotage: not promoting `usable` to `degraded` when the input was repaired -> usable
    d = make_depth((48, 64)).astype(np.float32)
    d[:10] = np.nan
    u8, notes, verdict = prepare_depth(d, (48, 64))
    assert verdict is None and (u8[:10] == 0).all() and "NaN" in notes[0]
    health, _ = estimate_health(d, _SaysClean(), hw=(48, 64))
    assert health.verdict == "degraded" and health.kind == "clean" and "NaN" in health.reason
    resized, _ = estimate_health(make_depth((24, 32)), _SaysClean(), hw=(48, 64))
    assert resized.verdict == "degraded" and "resized" in resized.reason
    assert estimate_health(make_depth((48, 64)), _SaysClean())[0].verdict == "usable"


# ------------------------------------------------------------------------------ features
def test_each_corruption_moves_its_fingerprint():
    # sabotage: counting zeros *with* a zero neighbour as isolated failed the dropout line
    d = make_depth((96, 128), 3)
    f = dict(zip(FEATURE_NAMES, depth_features(d)))
    rng = np.random.default_rng(0)
    g = {k: dict(zip(FEATURE_NAMES, depth_features(corrupt(d, k, 0.8, rng)))) for k in CORRUPTIONS}
    assert g["noise"]["noise_log"] > f["noise_log"] + 0.8
    assert g["quantize"]["empty_bins"] > f["empty_bins"] + 0.5
    assert g["dropout"]["zero_isolated"] > 0.15 > g["hole"]["zero_isolated"]
    assert g["dropout"]["zero_blocky"] < 0.1 < g["hole"]["zero_blocky"]
    assert g["hole"]["zero_blocky"] > 0.5 and g["hole"]["zero_border_jump"] > 0.1
    assert g["blur"]["sharpness_x"] < f["sharpness_x"] - 0.3
    assert g["banding"]["row_step_max"] > f["row_step_max"] + 0.3
    assert abs(g["scale_shift"]["p50"] - f["p50"]) > 0.02


def test_health_check_is_cheap():
    import time

    d = make_depth((480, 640))
    depth_features(d)
    start = time.perf_counter()
    for _ in range(3):
        depth_features(d)
    assert (time.perf_counter() - start) / 3 < 0.1  # ~5 ms here; GeomPrompt takes ~450 ms


def test_learned_head_and_calibrated_statistics_name_the_condition():
    # sabotage: shuffling the head's training labels gave ~1/9 accuracy
    train, held = _maps(8), _maps(4, start=100)
    x, k, s = labelled_features(train, per_map=18, seed=0)
    head = train_head(x, k, s, steps=200)
    stats = StatsHealth.calibrate(np.stack([depth_features(d) for d in train]))
    rng = np.random.default_rng(5)
    right = {"head": 0, "stats": 0}
    total = 0
    for d in held:
        for kind in KINDS:
            if kind == "clean":
                x_, truth = d, "usable"
            elif kind == "missing":
                x_, truth = np.zeros_like(d), "missing"
            else:
                x_, truth = corrupt(d, kind, rng.uniform(0.5, 1.0), rng), "degraded"
            total += 1
            for name, est in (("head", head), ("stats", stats)):
                right[name] += estimate_health(x_, est)[0].verdict == truth
    assert right["head"] / total >= 0.8, right
    assert right["stats"] / total >= 0.6, right


# -------------------------------------------------------------------------------- policy
def _frames_cms():
    """Clean frames are best on the sensor, missing ones on GeomPrompt, noisy ones on Recovery
    above severity 0.5 and on the sensor below."""
    k = 3
    good, bad = np.diag([50, 50, 50]), np.full((k, k), 16) - np.diag([10, 10, 10])
    kinds, sev, cms = [], [], []
    for i in range(30):
        kind = ("clean", "missing", "noise")[i % 3]
        s = {"clean": 0.0, "missing": 1.0, "noise": (i % 10) / 10}[kind]
        best = {"clean": 0, "missing": 2, "noise": 1 if s >= 0.5 else 0}[kind]
        cms.append([good if r == best else bad for r in range(3)])
        kinds.append(KINDS.index(kind))
        sev.append(s)
    return np.array(kinds), np.array(sev), np.array(cms)


def test_fit_policy_finds_the_best_route_per_kind_and_severity():
    # sabotage: searching only pairs without a Recovery band (a == b) never chose Recovery
    kinds, sev, cms = _frames_cms()
    policy = fit_policy(kinds, sev, cms)
    assert policy.route("clean", 0.0)[0] == "sensor"
    assert policy.route("missing", 1.0)[0] == "geomprompt"
    assert policy.route("noise", 0.2)[0] == "sensor"
    assert policy.route("noise", 0.7)[0] == "recovery"
    health = [
        type("H", (), {"kind": KINDS[k], "severity": s, "estimator": "stats", "verdict": "x"})
        for k, s in zip(kinds, sev)
    ]
    routes = policy_routes(health, policy)
    fitted = stream_miou(cms, routes)
    assert all(fitted > stream_miou(cms, [r] * len(cms)) + 1 for r in range(3))
    assert fitted == pytest.approx(stream_miou(cms, oracle_routes(cms)))
    # the expected mIoU of each route is shown with the choice, per kind and severity bin
    _, expected = policy.route("noise", 0.7)
    assert expected["recovery"] > expected["sensor"]


def test_unavailable_route_falls_back_to_the_best_expected_one():
    policy = RoutePolicy(
        {"missing": (0.0, 0.0)},
        {"missing": {"sensor": [None, None, None, 5.0], "recovery": [None, None, None, 9.0],
                     "geomprompt": [None, None, None, 30.0]}},
    )  # fmt: skip
    assert policy.route("missing", 1.0, ("sensor", "recovery"))[0] == "recovery"


def test_miou_of_counts_absent_classes_as_zero():
    cm = np.array([[4, 0, 0], [0, 4, 0], [0, 0, 0]])
    assert miou_of(cm) == pytest.approx(200 / 3)


# ---------------------------------------------------------------------------- hysteresis
def test_hysteresis_switches_fast_to_safer_routes_and_slowly_back():
    # sabotage: a symmetric patience (to_riskier = to_safer) made the flicker frame switch back
    s = RouteSmoother(to_safer=2, to_riskier=3)
    raw = ["sensor"] * 5 + ["geomprompt"] * 6 + ["sensor"] * 6
    decisive = [False] * 5 + [True] * 6 + [False] * 6
    out = [s.update(r, d) for r, d in zip(raw, decisive)]
    assert out[5] == "geomprompt"  # no depth at all: at once
    assert out[11:13] == ["geomprompt"] * 2 and out[13] == "sensor"  # back on the third frame
    s.reset()
    flicker = ["sensor"] * 4 + ["recovery"] + ["sensor"] * 4
    assert [s.update(r) for r in flicker] == ["sensor"] * 9  # one odd frame: no switch


# -------------------------------------------------------------------------------- stream
def test_stream_conditions_follow_the_mix_and_are_seeded():
    # sabotage: p_missing 0.15 -> 0.25 put the missing share outside its band
    c = draw_conditions(4000, seed=0)
    assert c == draw_conditions(4000, seed=0) and c != draw_conditions(4000, seed=1)
    share = {k: sum(x.kind == k for x in c) / len(c) for k in ("clean", "missing")}
    assert abs(share["clean"] - 0.3) < 0.03 and abs(share["missing"] - 0.15) < 0.025
    corrupted = [x for x in c if x.kind in CORRUPTIONS]
    assert {x.kind for x in corrupted} == set(CORRUPTIONS)
    sev = np.array([x.severity for x in corrupted])
    assert sev.min() >= 0.1 and sev.max() <= 1.0 and abs(sev.mean() - 0.55) < 0.03
    assert draw_conditions(100, seed=0) == c[:100]  # prefix-stable (eval's auto source)


def test_bursts_come_in_runs():
    c = draw_conditions(3000, seed=0, burst=6)
    runs = 1 + sum(a != b for a, b in zip(c, c[1:]))
    assert 3.5 < len(c) / runs < 8  # iid frames change ~every 1.3 frames
    iid = draw_conditions(3000, seed=0)
    assert len(iid) / (1 + sum(a != b for a, b in zip(iid, iid[1:]))) < 1.5


def test_frames_are_corrupted_as_eval_corrupts_them():
    d = make_depth((48, 64))
    got = apply_condition(d, Condition("noise", 0.4), index=7)
    assert np.array_equal(got, corrupt(d, "noise", 0.4, eval_rng(7, 12345)))
    assert not apply_condition(d, Condition("missing", 1.0), 0).any()
    assert apply_condition(d, Condition("clean"), 0) is d


# -------------------------------------------------------------------------------- router
def test_router_file_round_trip(tmp_path):
    train = _maps(4)
    x, k, s = labelled_features(train, per_map=9, seed=0)
    kinds, sev, cms = _frames_cms()
    router = Router(
        {"stats": StatsHealth(), "head": train_head(x, k, s, steps=50)},
        {"stats": fit_policy(kinds, sev, cms), "head": fit_policy(kinds, sev, cms)},
        "head",
    )
    router.save(tmp_path)
    back = load_router(tmp_path)
    d = corrupt(make_depth((48, 64), 9), "noise", 0.6, np.random.default_rng(0))
    a, b = router.decide(d, (48, 64)), back.decide(d, (48, 64))
    assert a.route == b.route and a.health.kind == b.health.kind
    assert a.health.probabilities == pytest.approx(b.health.probabilities, abs=1e-5)
    (tmp_path / "router.json").write_text(json.dumps({"format": "geomprompt-router"}))
    with pytest.raises(ValueError, match="fit it again"):
        load_router(tmp_path)
    with pytest.raises(FileNotFoundError, match="fit-router"):
        load_router(tmp_path / "nowhere")


def test_default_router_routes_clean_missing_and_degraded():
    from geomprompt.data.synth.render import depth_to_uint8
    from geomprompt.data.synth.writer import render_item

    r = Router.default()  # thresholds calibrated on generated scenes: use one
    d = depth_to_uint8(render_item(0, "test", 2, (96, 128)).depth)
    assert r.decide(d, (96, 128)).route == "sensor"
    assert r.decide(np.zeros_like(d), (96, 128)).route == "geomprompt"
    noisy = corrupt(d, "noise", 0.7, np.random.default_rng(0))
    assert r.decide(noisy, (96, 128)).route == "recovery"
    assert r.decide(None, (96, 128), available=("sensor", "recovery")).route == "recovery"
    assert set(ROUTES) == {"sensor", "recovery", "geomprompt"}

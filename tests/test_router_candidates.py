"""The fixed policies as candidates of ``fit-router``: on hand-built validation streams whose
per-frame confusion matrices are written down, the router keeps always-Recovery where it beats
every fitted policy and the fitted policy where that is better; ``router.json`` records the
choice (files without it route as before) and a fixed choice routes every frame.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from geomprompt.evaluation.routed.fit import choose_router
from geomprompt.evaluation.routed.stream_eval import stream_markdown
from geomprompt.routing.health import StatsHealth
from geomprompt.routing.router import Router, load_router
from geomprompt.routing.scoring import choose_policy
from geomprompt.routing.stream import Condition, StreamFrames
from test_routing_known import (
    CONDITIONS,
    GEOMPROMPT,
    KNOWN,
    PERFECT,
    RECOVERY_MISSING,
    SENSOR_MISSING,
    _router,
    _scene,
    _summary,
)

HW = (96, 128)
#: A clean frame then a missing one; 2 classes, 4 pixels each, per route (sensor, Recovery,
#: GeomPrompt). Coordinate ascent of the thresholds from the default policy (clean -> sensor,
#: missing -> GeomPrompt: [[4,4],[4,4]], 33.33) finds no single kind whose move helps, but the
#: fitted policy routes each frame to the best route of its kind (Recovery for both: frame mIoU
#: 41.1 vs 25.0 clean, 62.5 vs 25.0 missing), i.e. always-Recovery ([[5,3],[3,5]], 45.45):
#: always-sensor 26.95, always-GeomPrompt 22.62. The fixed policy wins the tie.
STUCK = [
    [[[0, 4], [0, 4]], [[4, 0], [3, 1]], [[0, 4], [2, 2]]],
    [[[2, 2], [3, 1]], [[1, 3], [0, 4]], [[4, 0], [4, 0]]],
]
STUCK_MIOU = {"always-sensor": 26.95, "always-recovery": 45.45, "always-geomprompt": 22.62,
              "auto-stats": 45.45}  # fmt: skip


def _stream(cms: list, kinds: list[str]) -> StreamFrames:
    """A validation stream of ``cms`` ``(N,3,2,2)``: a generated scene's depth on clean frames,
    zeros on missing ones."""
    depths = [_scene(0) if k == "clean" else np.zeros(HW, np.uint8) for k in kinds]
    conditions = [Condition(k, 1.0 if k == "missing" else 0.0) for k in kinds]
    n = len(kinds)
    return StreamFrames(conditions, list(range(n)), [f"f{i}" for i in range(n)], depths,
                        np.array(cms, np.int64), ["a", "b"])  # fmt: skip


def _saved(router: Router, tmp_path, drop: tuple[str, ...] = ()) -> dict:
    data = json.loads(router.save(tmp_path).read_text())
    for key in drop:
        del data[key]
    (tmp_path / "router.json").write_text(json.dumps(data))
    return data


def test_always_recovery_is_kept_where_it_beats_every_fitted_policy(tmp_path):
    # sabotage: choose_policy returning f"fitted:{best_fitted}" always kept the stuck thresholds
    # (chosen fitted:stats)
    frames = _stream(STUCK, ["clean", "missing"])
    router, scores = choose_router(frames, {"stats": StatsHealth()})
    val = scores["validation_miou"]
    assert {k: val[k] for k in STUCK_MIOU} == pytest.approx(STUCK_MIOU, abs=0.01)
    assert scores["chosen"] == router.chosen == "always-recovery" and router.fixed == "recovery"
    assert val["auto"] == val["always-recovery"] and scores["estimator"] == "stats"
    # the stream table of that router: auto is always-Recovery, every frame on Recovery
    result = _summary(frames, router)
    assert result["health"]["stats"]["kind_accuracy"] == 100.0  # clean and missing named right
    assert result["chosen"] == "always-recovery"
    assert result["miou"]["auto"] == result["miou"]["always-recovery"] == 45.45
    assert result["miou"]["auto-stats"] == pytest.approx(45.45, abs=0.01)
    assert result["route_share"] == {"sensor": 0.0, "recovery": 1.0, "geomprompt": 0.0}
    assert result["auto_minus_best_fixed"] == 0.0
    assert "auto follows a fixed policy: always GeomPrompt-Recovery" in stream_markdown(result)
    # router.json records the choice, and the loaded router routes as fitted
    assert _saved(router, tmp_path)["chosen"] == "always-recovery"
    back = load_router(tmp_path)
    assert back.chosen == "always-recovery"
    assert [back.decide(d, HW).route for d in frames.depths] == ["recovery", "recovery"]


def test_the_fitted_policy_is_kept_where_it_is_better(tmp_path):
    # sabotage: choose_policy taking the best fixed policy whatever its score (no comparison)
    # chose always-geomprompt (58.33)
    cms = [[PERFECT, PERFECT, GEOMPROMPT] if c == "clean" else
           [SENSOR_MISSING, RECOVERY_MISSING, GEOMPROMPT] for c in CONDITIONS]  # fmt: skip
    frames = _stream(cms, CONDITIONS)
    router, scores = choose_router(frames, {"stats": StatsHealth()})
    val = scores["validation_miou"]
    fixed = {k: v for k, v in KNOWN.items() if k != "oracle"}
    assert {k: val[k] for k in fixed} == pytest.approx(fixed, abs=0.01)
    # clean -> sensor, missing -> GeomPrompt: the oracle here
    assert val["auto"] == val["auto-stats"] == pytest.approx(KNOWN["oracle"], abs=0.01)
    assert scores["chosen"] == router.chosen == "fitted:stats" and router.fixed is None
    assert _saved(router, tmp_path)["chosen"] == "fitted:stats"
    routes = [load_router(tmp_path).decide(d, HW).route for d in frames.depths]
    assert routes == ["sensor" if c == "clean" else "geomprompt" for c in CONDITIONS]
    result = _summary(frames, router)
    assert (
        result["chosen"] == "fitted:stats"
        and result["miou"]["auto"] == result["miou"]["auto-stats"]
    )
    assert "(fitted:stats)" in stream_markdown(result)


def test_ties_go_to_the_fixed_policy_then_to_the_head():
    # sabotage: `>=` as `>` in choose_policy kept the fitted policy at an equal score
    assert choose_policy({"stats": 40.0, "head": 41.0}, {"always-recovery": 41.0}) == (
        "always-recovery"
    )
    assert choose_policy({"stats": 41.0, "head": 41.0}, {"always-recovery": 40.9}) == "fitted:head"
    assert choose_policy({"stats": 42.0, "head": 41.0}, {"always-recovery": 40.0}) == "fitted:stats"
    tie = {"always-sensor": 40.0, "always-recovery": 40.0, "always-geomprompt": 39.0}
    assert choose_policy({"stats": 30.0}, tie) == "always-sensor"


def test_a_router_file_without_chosen_routes_with_its_fitted_policy(tmp_path):
    # sabotage: from_dict reading a missing "chosen" as "always-recovery" routed every frame
    # to Recovery
    router = _router({"missing": "geomprompt", "*": "sensor"})
    assert "chosen" not in _saved(router, tmp_path, drop=("chosen",))
    old = load_router(tmp_path)
    assert old.chosen == "fitted:stats" and old.fixed is None
    assert old.decide(_scene(1), HW).route == "sensor"
    assert old.decide(np.zeros(HW, np.uint8), HW).route == "geomprompt"
    data = json.loads((tmp_path / "router.json").read_text())
    (tmp_path / "router.json").write_text(json.dumps({**data, "chosen": "always-oracle"}))
    with pytest.raises(ValueError, match="'chosen' is 'always-oracle', expected 'fitted:stats'"):
        load_router(tmp_path)


def test_a_fixed_choice_routes_every_depth_to_its_route():
    # sabotage: decide following self.policies[self.estimator] instead of self.policy sent the
    # clean scene to the sensor and the missing depth to GeomPrompt
    scene = _scene(2)
    noisy = np.clip(scene + np.random.default_rng(0).normal(0, 40, scene.shape), 0, 255)
    depths = [scene, np.zeros(HW, np.uint8), noisy.astype(np.uint8), None]
    for route in ("sensor", "recovery", "geomprompt"):
        router = Router.default()
        router.fixed = route
        # missing depth (all zero, none) never goes to the sensor: the fitted policy's route
        want = [route if route != "sensor" or i in (0, 2) else "geomprompt" for i in range(4)]
        assert [router.decide(d, HW).route for d in depths] == want, route
        video = [router.decide(d, HW, sequence=True).route for d in depths * 2]
        if route != "sensor":
            assert video == want * 2, route
        else:  # back from GeomPrompt to the sensor after the hysteresis, never on missing depth
            assert video[0] == "sensor" and set(video) == {"sensor", "geomprompt"}, video
            assert all(video[i] == "geomprompt" for i in (1, 3, 5, 7)), video
    # a fixed route whose module is not loaded: the fitted policy picks among the others
    router = Router.default()
    router.fixed = "recovery"
    avail = ("sensor", "geomprompt")
    assert [router.decide(d, HW, avail).route for d in depths[:2]] == ["sensor", "geomprompt"]
    with pytest.raises(ValueError, match="fixed route is one of"):
        Router(router.estimators, router.policies, fixed="oracle")

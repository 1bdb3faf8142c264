"""Routing against answers worked out by hand: a five-frame stream through stand-in modules whose
confusion matrices are known, the stream table and routing confusion of routers whose choices
are known, a health record with a known confusion, the hysteresis frame by frame, how well the
estimators name a corruption and its severity, and the validation images of ``--val-split auto``.
"""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch import nn

from geomprompt.corruptions import CORRUPTIONS, corrupt
from geomprompt.evaluation.protocols import make_protocol
from geomprompt.evaluation.routed.latency import test_depth as make_depth
from geomprompt.evaluation.routed.routes import run_routes
from geomprompt.routing.health import KINDS, DepthHealth, StatsHealth, estimate_health
from geomprompt.routing.policy import RoutePolicy
from geomprompt.routing.router import Router
from geomprompt.routing.stream import Condition, StreamFrames

HW = 32
#: Per-frame confusion matrices (rows: truth class 0/1, columns: prediction) of the stand-ins
#: below on a 32x32 frame whose top half is class 0 and bottom half class 1 (512 pixels each).
PERFECT = [[512, 0], [0, 512]]  # sensor and Recovery on clean depth
SENSOR_MISSING = [[512, 0], [512, 0]]  # all-zero depth: everything class 0
RECOVERY_MISSING = [[256, 256], [256, 256]]  # fills the left half only
GEOMPROMPT = [[256, 256], [0, 512]]  # rows 8.. class 1, whatever the depth
CONDITIONS = ["clean", "missing", "clean", "missing", "missing"]
#: Frame mIoU (over the classes present): sensor 100 / 25, Recovery 100 / 33.33, GeomPrompt 58.33.
#: The oracle: sensor on clean frames (ties go to the route using more of the sensor),
#: GeomPrompt on missing ones. Stream mIoU (one confusion matrix, both classes):
#: always-sensor [[2560,0],[1536,1024]] -> (0.625 + 0.4) / 2 = 51.25;
#: always-recovery [[1792,768],[768,1792]] -> 1792/3328 = 53.85;
#: always-geomprompt [[1280,1280],[0,2560]] -> (0.5 + 0.6667) / 2 = 58.33;
#: oracle [[1792,768],[0,2560]] -> (0.7 + 0.7692) / 2 = 73.46.
KNOWN = {"always-sensor": 51.25, "always-recovery": 53.85, "always-geomprompt": 58.33,
         "oracle": 73.46}  # fmt: skip


class _Segmenter(nn.Module):
    """Class 1 where the depth it is given is above 100 (of 255), else class 0."""

    num_classes = 2

    def depth_input_from_u8(self, d: torch.Tensor) -> torch.Tensor:
        return d / 255.0

    def depth_input_from_prompt(self, p: torch.Tensor) -> torch.Tensor:
        return p

    def rgb_input(self, rgb: torch.Tensor) -> torch.Tensor:
        return rgb

    def forward_native(self, rgb: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        one = (depth[:, :1] > 100 / 255).float()
        return 10 * torch.cat([1 - one, one], 1)


class _Recovery(nn.Module):
    """Repairs the zeros of the left half of the depth it is given (to 200)."""

    def forward_u8(self, rgb: torch.Tensor, d: torch.Tensor):
        out = d.clone()
        left = out[..., : out.shape[-1] // 2]
        left[left == 0] = 200
        return out / 255.0, None, out


class _GeomPrompt(nn.Module):
    """A prompt of class 1 from row 8 on, from the RGB alone."""

    def forward(self, rgb: torch.Tensor):
        p = torch.zeros(rgb.shape[0], 1, *rgb.shape[-2:])
        p[..., 8:, :] = 1.0
        return p, None, p


class _Frames:
    """Five images: top half class 0 at depth 50, bottom half class 1 at depth 200."""

    class_names = ["top", "bottom"]

    def __len__(self) -> int:
        return 5

    def __getitem__(self, i: int) -> dict:
        label = np.zeros((HW, HW), np.uint8)
        label[HW // 2 :] = 1
        depth = np.where(label == 1, 200, 50).astype(np.uint8)
        rgb = np.full((HW, HW, 3), 40 + i, np.uint8)
        return {"rgb": rgb, "depth_u8": depth, "label": label, "name": f"f{i}", "index": i}


@pytest.fixture(scope="module")
def frames() -> StreamFrames:
    conditions = [Condition(c, 1.0 if c == "missing" else 0.0) for c in CONDITIONS]
    return run_routes(
        _Frames(), _Segmenter(), _GeomPrompt(), _Recovery(), make_protocol("single"),
        conditions=conditions, progress=False,
    )  # fmt: skip


def test_every_route_runs_on_the_frames_corrupted_depth(frames):
    # sabotage: run_routes transforming the clean raw sample (item = transform(raw)) gave the
    # sensor and Recovery routes the clean depth of the missing frames (PERFECT there)
    expected = [
        [PERFECT, PERFECT, GEOMPROMPT] if c == "clean" else
        [SENSOR_MISSING, RECOVERY_MISSING, GEOMPROMPT] for c in CONDITIONS
    ]  # fmt: skip
    assert frames.cms.tolist() == expected
    assert [bool(d.any()) for d in frames.depths] == [c == "clean" for c in CONDITIONS]


class _FramesWithReader(_Frames):
    """:class:`_Frames` whose names say which process read them."""

    def __getitem__(self, i: int) -> dict:
        return {**super().__getitem__(i), "name": f"f{i}@{os.getpid()}"}


def test_frames_read_on_worker_processes_are_the_same_frames(frames):
    # sabotage: the DataLoader built with num_workers=0 whatever `workers` says: the frames
    # were read in this process
    conditions = [Condition(c, 1.0 if c == "missing" else 0.0) for c in CONDITIONS]
    read = run_routes(
        _FramesWithReader(), _Segmenter(), _GeomPrompt(), _Recovery(), make_protocol("single"),
        conditions=conditions, progress=False, workers=2,
    )  # fmt: skip
    names, readers = zip(*(n.split("@") for n in read.names))
    assert list(names) == frames.names and str(os.getpid()) not in readers
    assert read.cms.tolist() == frames.cms.tolist()
    assert [d.tolist() for d in read.depths] == [d.tolist() for d in frames.depths]


def _router(policy: dict[str, str]) -> Router:
    """The default router whose statistics policy sends each kind to ``policy[kind]`` (else
    ``policy["*"]``)."""
    at = {"sensor": (1.01, 1.01), "recovery": (-0.01, 1.01), "geomprompt": (-0.01, -0.01)}
    r = Router.default()
    r.policies["stats"] = RoutePolicy({k: at[policy.get(k, policy["*"])] for k in KINDS})
    return r


def _summary(frames, router):
    from geomprompt.evaluation.routed.stream_eval import _summary as summary

    cfg = SimpleNamespace(segmenter="stub", data="d", split="test", seed=0, burst=1.0, router=None)
    return summary(cfg, frames, router, "single", len(frames.indices))[0]


def test_stream_table_of_known_routers(frames):
    # sabotage: rows["auto"] = rows["always-sensor"] gave 51.25 for the always-Recovery router;
    # the routing confusion transposed put its counts in the Recovery row
    result = _summary(frames, _router({"*": "recovery"}))
    table = result["miou"]
    assert {k: table[k] for k in KNOWN} == pytest.approx(KNOWN, abs=0.01)
    assert table["auto"] == table["auto-stats"] == table["always-recovery"]
    assert result["route_share"] == {"sensor": 0.0, "recovery": 1.0, "geomprompt": 0.0}
    # rows: oracle (sensor, GeomPrompt, sensor, GeomPrompt, GeomPrompt); columns: Recovery
    assert result["routing_confusion"] == [[0, 2, 0], [0, 0, 0], [0, 3, 0]]
    assert result["auto_minus_best_fixed"] == pytest.approx(53.846 - 58.333, abs=0.006)
    assert result["gap_closed"] == pytest.approx((53.846 - 58.333) / (73.462 - 58.333), abs=1e-3)
    # missing -> GeomPrompt, the rest -> sensor is the oracle here: the whole gap closed
    best = _summary(frames, _router({"missing": "geomprompt", "*": "sensor"}))
    assert best["miou"]["auto"] == pytest.approx(73.46, abs=0.01) and best["gap_closed"] == 1.0
    assert best["routing_confusion"] == [[2, 0, 0], [0, 0, 0], [0, 0, 3]]


def _health(kind: str, severity: float) -> DepthHealth:
    verdict = "usable" if kind == "clean" else "missing" if kind == "missing" else "degraded"
    return DepthHealth(verdict, kind, severity, "stub", estimator="stats")


def test_health_scores_of_a_known_record():
    # sabotage: DEGRADED_FROM = 0.0 counted the severity-0.3 dropout frame (6 frames, 83.33%);
    # the trace replaced by its first cell gave 20%
    from geomprompt.routing.scoring import health_scores

    truth = [("clean", 0.0), ("missing", 1.0), ("noise", 0.8), ("dropout", 0.3), ("hole", 0.9),
             ("blur", 0.6)]  # fmt: skip
    guess = [("clean", 0.0), ("missing", 1.0), ("noise", 0.7), ("hole", 0.5), ("hole", 0.6),
             ("clean", 0.0)]  # fmt: skip
    frames = SimpleNamespace(conditions=[Condition(k, s) for k, s in truth])
    scores = health_scores(frames, [_health(k, s) for k, s in guess])
    # rows = truth (usable, degraded, missing); the dropout at 0.3 is below "degraded"
    assert scores["confusion_3way"] == [[1, 0, 0], [1, 2, 0], [0, 0, 1]]
    assert scores["frames_3way"] == 5 and scores["accuracy_3way"] == 80.0
    assert scores["kind_accuracy"] == pytest.approx(100 * 4 / 6, abs=0.01)
    kinds = np.array(scores["confusion_kinds"])
    assert kinds[KINDS.index("dropout"), KINDS.index("hole")] == 1
    assert kinds[KINDS.index("blur"), KINDS.index("clean")] == 1 and np.trace(kinds) == 4
    assert scores["severity_mae"] == pytest.approx((0.1 + 0.3) / 2)  # noise and hole


def _scene(seed: int) -> np.ndarray:
    from geomprompt.data.synth.render import depth_to_uint8
    from geomprompt.data.synth.writer import render_item

    return depth_to_uint8(render_item(0, "test", seed, (96, 128)).depth)


def test_video_switches_on_the_first_frame_without_depth_and_back_two_after():
    # sabotage: decisive = False switched one frame late (to_safer = 2); a patience of 5
    # (to_riskier) came back four frames after the depth returned
    from geomprompt.routing.policy import RouteSmoother
    from geomprompt.routing.scoring import policy_routes

    start, end = 3, 7  # no depth on frames 3..6
    depths = [np.zeros((96, 128), np.uint8) if start <= i < end else _scene(i) for i in range(12)]
    router = Router.default()  # its own hysteresis settings, not passed here
    routes = [router.decide(d, (96, 128), sequence=True).route for d in depths]
    expected = ["sensor"] * start + ["geomprompt"] * (end - start + 2) + ["sensor"] * 3
    assert routes == expected, routes
    # the stream's hysteresis row routes the same way
    health = [router.health(d, (96, 128))[0] for d in depths]
    again = policy_routes(health, router.policies["stats"], RouteSmoother())
    assert [("sensor", "recovery", "geomprompt")[i] for i in again] == expected


def _scores(estimator, held, rng) -> dict[str, float]:
    rows = []
    for d in held:
        for kind in CORRUPTIONS:
            for severity in (0.3, 0.6, 0.9):
                h, _ = estimate_health(corrupt(d, kind, severity, rng), estimator)
                rows.append((kind, severity, h.kind, h.severity))
    right = [r for r in rows if r[0] == r[2]]
    per_kind = {c: np.mean([r[0] == r[2] for r in rows if r[0] == c]) for c in CORRUPTIONS}
    return {
        "kind": len(right) / len(rows),
        **per_kind,
        "severity_corr": float(np.corrcoef([r[1] for r in right], [r[3] for r in right])[0, 1]),
        "severity_mae": float(np.mean([abs(r[1] - r[3]) for r in right])),
    }


def test_estimators_name_the_kind_and_its_severity():
    # sabotage: StatsHealth returning "hole" for dropout and "dropout" for hole failed both kinds;
    # a constant severity (stats or head) has no correlation with the true one (nan)
    from geomprompt.routing.features import depth_features
    from geomprompt.routing.head import labelled_features, train_head

    train = [make_depth((48, 64), s) for s in range(8)]
    held = [make_depth((48, 64), s) for s in range(100, 104)]
    stats = StatsHealth.calibrate(np.stack([depth_features(d) for d in train]))
    head = train_head(*labelled_features(train, per_map=18, seed=0), steps=200)
    # here (seed 5): stats kinds 88%, severity r 0.56, MAE 0.15; head 98%, r 0.88, MAE 0.09
    s = _scores(stats, held, np.random.default_rng(5))
    assert s["kind"] >= 0.8 and s["dropout"] == s["hole"] == 1.0, s
    assert s["severity_corr"] > 0.4 and s["severity_mae"] < 0.25, s
    h = _scores(head, held, np.random.default_rng(5))
    assert h["kind"] >= 0.9 and h["dropout"] == h["hole"] == 1.0, h
    assert h["severity_corr"] > 0.7 and h["severity_mae"] < 0.15, h


def test_val_split_auto_fits_on_the_images_training_held_out(tmp_path):
    # sabotage: validation_images carving with the fit's --seed instead of the run's, or taking
    # the training images (perm[n_val:]), gave other indices
    import yaml

    from geomprompt.evaluation.routed.config import FitRouterConfig
    from geomprompt.evaluation.routed.fit import validation_images
    from geomprompt.training.config import PromptTrainConfig
    from geomprompt.training.tasks import split_train_val
    from helpers import write_tiny_dataset

    data = write_tiny_dataset(tmp_path / "data", n_train=12, n_test=1, size=(16, 16))
    run = tmp_path / "rec"  # a training run folder: its best/ checkpoint, its config.yaml
    (run / "best").mkdir(parents=True)
    for name in ("config.json", "model.safetensors"):
        (run / "best" / name).write_text("{}")
    (run / "config.yaml").write_text(yaml.safe_dump({"val_fraction": 0.25, "seed": 7}))
    trained = PromptTrainConfig(data=str(data), segmenter="dformer_tiny", segmenter_checkpoint="s",
                                val_fraction=0.25, seed=7, out="o")  # fmt: skip
    train, held_out = split_train_val(trained)
    cfg = FitRouterConfig(data=str(data), segmenter="dformer_tiny", segmenter_checkpoint="s",
                          recovery_checkpoint=str(run), prompt_checkpoint="p", seed=0, out="r")  # fmt: skip
    _, images, where = validation_images(cfg)
    assert images == list(held_out.indices) and len(images) == 3, (images, held_out.indices)
    assert not set(images) & set(train.indices) and "seed 7" in where


def test_health_latency_of_stand_ins_with_known_times():
    # sabotage: reporting the first estimator's time instead of the router's own (1 ms, not 5),
    # or the ratio inverted, changed the known answer
    import time

    from geomprompt.evaluation.routed.latency import health_latency

    class _Slow(nn.Module):
        def forward(self, x):
            time.sleep(0.040)
            return x

    waits = {"stats": 0.001, "head": 0.005}  # the health check of each estimator, seconds
    router = Router.default()
    router.estimators, router.estimator = dict.fromkeys(waits), "head"
    router.using = lambda name: SimpleNamespace(decide=lambda d, hw: time.sleep(waits[name]))
    lat = health_latency((32, 32), prompt=_Slow(), router=router, runs=3, warmup=1)
    # sleep only overshoots (a loaded machine: by a few ms); medians of 3 runs
    assert 1.0 <= lat["health_ms"]["stats"] < 5.0 <= lat["health_check_ms"] < 30.0, lat
    assert 40.0 <= lat["geomprompt_ms"] < 120.0 and lat["estimator"] == "head", lat
    assert lat["ratio"] == pytest.approx(lat["health_check_ms"] / lat["geomprompt_ms"], rel=1e-3)
    assert 0.04 < lat["ratio"] < 0.75, lat

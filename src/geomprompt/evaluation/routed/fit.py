"""``geomprompt fit-router``: the health head from free labels, the thresholds from a validation
stream (the routing of :mod:`geomprompt.routing`, docs/routing.md; corruptions of "GeomPrompt",
authors' code kja7/geomprompt, MIT).

1. The health head learns the condition of the train split's depth maps, each made clean,
   missing or corrupted many times over (:func:`~geomprompt.routing.head.labelled_features`);
   the statistics' thresholds are calibrated on the same maps left clean.
2. A validation stream (the mixed-failure stream of :mod:`geomprompt.routing.stream` over
   validation images) runs every route on every frame; for each health estimator the policy's
   thresholds are fitted to maximise the stream's mIoU (:func:`~.policy.fit_policy`).
3. The candidates are the fitted policies and the fixed ones (every frame on the sensor depth,
   on Recovery, on GeomPrompt); the one with the highest validation mIoU routes, a fixed one
   where it is at least as good as the best fitted one
   (:func:`~geomprompt.routing.scoring.choose_policy`). On the validation stream, auto is
   therefore never below the best fixed policy.
4. ``OUT/router.json`` keeps both estimators, their policies and the choice (``chosen``:
   ``fitted:<estimator>`` or ``always-<route>``), ``OUT/fit.json`` the validation scores.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.evaluation.routed.config import FitRouterConfig
from geomprompt.evaluation.routed.routes import load_routing, start_command, stream_of
from geomprompt.routing.policy import NOISE_Z

__all__ = ["choose_router", "fit_router", "validation_images"]


def _run_settings(checkpoint: str | os.PathLike) -> dict[str, Any]:
    """``val_fraction`` and ``seed`` of the training run a checkpoint came from, if known."""
    import yaml

    from geomprompt.models.io import resolve_checkpoint_dir

    folder = resolve_checkpoint_dir(checkpoint)
    for candidate in (folder / "config.yaml", folder.parent / "config.yaml"):
        if candidate.is_file():
            try:
                data = yaml.safe_load(candidate.read_text()) or {}
            except yaml.YAMLError:
                return {}
            return {k: data[k] for k in ("val_fraction", "seed", "val_split") if k in data}
    return {}


def validation_images(cfg: FitRouterConfig):
    """``(dataset, image indices, description)`` of the validation stream."""
    from geomprompt.data import RGBDDataset

    if cfg.val_split != "auto":
        root = cfg.val_data or cfg.data
        dataset = RGBDDataset(root, cfg.val_split)
        return dataset, list(range(len(dataset))), f"{root} split {cfg.val_split}"
    if cfg.val_data is not None:
        raise ValueError(
            "--val-data needs --val-split NAME (a split file of that folder); --val-split "
            "auto carves the validation images from --data's train split"
        )
    dataset = RGBDDataset(cfg.data, "train")
    run = _run_settings(cfg.recovery_checkpoint)
    fraction = cfg.val_fraction if cfg.val_fraction is not None else run.get("val_fraction", 0.1)
    fraction = float(fraction)
    seed = int(run.get("seed", cfg.seed))
    n = len(dataset)
    n_val = max(1, int(round(fraction * n)))
    if n_val >= n:
        raise ValueError(f"{cfg.data}: the train split has {n} images, too few to carve from")
    images = sorted(np.random.default_rng(seed).permutation(n)[:n_val].tolist())
    return (
        dataset,
        images,
        f"{cfg.data} train, {n_val} images carved (fraction {fraction}, seed {seed})",
    )


def _head_maps(data: str, count: int) -> list[np.ndarray]:
    from geomprompt.data import RGBDDataset
    from geomprompt.data.dataset import load_depth

    entries = RGBDDataset(data, "train").entries
    step = max(1, len(entries) // count)
    return [load_depth(e.depth) for e in entries[::step][:count]]


def _estimators(cfg: FitRouterConfig) -> tuple[dict[str, Any], dict[str, int]]:
    """The two health estimators, from the train split's depth maps: ``({"stats", "head"},
    what the head learned from)``."""
    from geomprompt.routing.features import depth_features
    from geomprompt.routing.head import labelled_features, train_head
    from geomprompt.routing.health import StatsHealth

    maps = _head_maps(cfg.data, cfg.head_maps)
    stats = StatsHealth.calibrate(np.stack([depth_features(d) for d in maps]))
    feats, kinds, sevs = labelled_features(maps, cfg.head_per_map, cfg.seed)
    head = train_head(feats, kinds, sevs, steps=cfg.head_steps, seed=cfg.seed)
    return {"stats": stats, "head": head}, {"maps": len(maps), "samples": int(len(kinds))}


def _fit_policies(
    frames: Any, estimators: dict[str, Any], noise_z: float
) -> tuple[dict, dict, dict, dict]:
    """Per estimator, the policy fitted to the stream's mIoU, its scores, its unrounded
    stream mIoU and its route per frame: ``(policies, scores, mious, routes)``."""
    from geomprompt.routing.health import KINDS
    from geomprompt.routing.policy import fit_policy
    from geomprompt.routing.scoring import (
        health_of_frames,
        health_scores,
        policy_routes,
        stream_miou,
    )

    policies, scores, mious, routes = {}, {}, {}, {}
    groups = np.asarray(frames.indices)
    for name, estimator in estimators.items():
        health = health_of_frames(frames, estimator)
        k = np.array([KINDS.index(h.kind) for h in health])
        s = np.array([h.severity for h in health])
        policies[name] = fit_policy(k, s, frames.cms, groups=groups, noise_z=noise_z)
        routes[name] = policy_routes(health, policies[name])
        mious[name] = stream_miou(frames.cms, routes[name])
        scores[name] = {"auto_miou": round(mious[name], 2), **health_scores(frames, health)}
    return policies, scores, mious, routes


def choose_router(
    frames: Any, estimators: dict[str, Any], noise_z: float = NOISE_Z
) -> tuple[Any, dict[str, Any]]:
    """The router of a validation stream: each estimator's fitted policy, then the best of
    them and the fixed policies, a candidate beating a simpler one only by more than
    ``noise_z`` bootstrap standard errors over the validation images.

    Args:
        frames: the :class:`~geomprompt.routing.stream.StreamFrames` of the validation stream
            (``cms`` ``(N,3,K,K)``: every route on every frame).
        estimators: ``{name: health estimator}``.
        noise_z: the lead over the simpler candidate a choice needs, in standard errors
            (0: any lead).

    Returns:
        ``(Router, scores)``: ``scores`` holds ``estimator`` (the best fitted one, whose health
        estimate comes with every decision), ``chosen``, ``validation_miou`` (every candidate
        and ``auto``, the chosen one), ``validation_se`` (the standard error of each lead that
        was weighed), ``oracle_miou`` and ``health``.
    """
    from geomprompt.routing.policy import ROUTES, RouteSmoother, bootstrap_se
    from geomprompt.routing.router import Router
    from geomprompt.routing.scoring import choose_policy, fixed_mious, oracle_routes, stream_miou

    policies, scores, mious, fitted_routes = _fit_policies(frames, estimators, noise_z)
    fixed = fixed_mious(frames.cms)
    n = len(frames.cms)
    routes_of = {f"always-{r}": np.full(n, i, np.int64) for i, r in enumerate(ROUTES)}
    routes_of.update({f"fitted:{k}": v for k, v in fitted_routes.items()})
    weighed: dict[str, float] = {}

    def se(a: str, b: str) -> float:
        value = bootstrap_se(frames.cms, routes_of[a], routes_of[b], np.asarray(frames.indices))
        weighed[f"{a} vs {b}"] = round(value, 3)
        return value

    chosen = choose_policy(mious, fixed, se, noise_z)
    best = choose_policy(mious, {}).split(":", 1)[1]
    candidates = {**fixed, **{f"auto-{n}": v for n, v in mious.items()}}
    auto = fixed[chosen] if chosen in fixed else mious[best]
    route = chosen[len("always-") :] if chosen in fixed else None
    validation = {k: round(v, 2) for k, v in {**candidates, "auto": auto}.items()}
    router = Router(estimators, policies, best, RouteSmoother(), fixed=route)
    router.info = {"chosen": chosen, "validation_miou": validation}
    return router, {
        "estimator": best,
        "chosen": chosen,
        "validation_miou": validation,
        "validation_se": weighed,
        "noise_z": noise_z,
        "oracle_miou": round(stream_miou(frames.cms, oracle_routes(frames.cms)), 2),
        "health": scores,
    }


def check_validation_stream(conditions: list[Any], where: str) -> None:
    """A ``ValueError`` when every frame of the validation stream has one depth condition (the
    fit could not tell when to leave the sensor depth); a warning when it holds no clean or no
    missing depth (that part of the policy keeps its default)."""
    from geomprompt import checks

    kinds = [c.kind for c in conditions]
    more = "add frames: --passes N, more validation images (--max-images, --val-split), or a smaller --burst"
    if len(set(kinds)) < 2:
        raise ValueError(
            f"the validation stream ({where}) has {len(kinds)} frame(s), all of depth condition "
            f"{kinds[0]}: a router fitted on it cannot tell when to leave the sensor depth; {more}"
        )
    absent = [k for k in ("clean", "missing") if k not in kinds]
    if absent:
        checks.warn_once(
            "fit-router-conditions",
            f"the validation stream ({where}, {len(kinds)} frames) holds no {' and no '.join(absent)} "
            f"depth: the router keeps the default routes for it; {more}",
        )


def fit_router(cfg: FitRouterConfig) -> dict[str, Any]:
    """Fit a router as ``cfg`` says; writes ``OUT/router.json``, ``OUT/fit.json`` and
    ``OUT/config.yaml``; returns what ``fit.json`` holds."""
    from geomprompt.config import write_config
    from geomprompt.routing.stream import draw_conditions
    from geomprompt.utils import write_json

    start = start_command(cfg, "fit-router")
    dataset, images, where = validation_images(cfg)
    if cfg.max_images is not None:
        images = images[: cfg.max_images]
    images = images * cfg.passes
    conditions = draw_conditions(len(images), cfg.seed, cfg.burst)
    check_validation_stream(conditions, where)  # before the modules load and the head trains
    mods = load_routing(cfg)
    estimators, head_training = _estimators(cfg)
    frames = stream_of(cfg, mods, dataset, images, conditions)
    router, scores = choose_router(frames, estimators, cfg.noise_z)
    fit = {
        "segmenter": cfg.segmenter,
        "validation": where,
        "frames": len(images),
        "protocol": mods.protocol.name,
        **scores,
        "head_training": head_training,
        "seconds": round(time.time() - start, 1),
    }
    keep = ("segmenter", "validation", "frames", "protocol", "chosen", "validation_miou")
    router.info = {k: fit[k] for k in keep}
    out = Path(cfg.out)
    router.save(out)
    write_json(out / "fit.json", fit)
    write_config(cfg, out / "config.yaml")
    return fit

"""``geomprompt stream-eval``: fixed policies, auto and the oracle on the mixed-failure stream.

For the routing of :mod:`geomprompt.routing` (docs/routing.md) between the frozen segmenter's
sensor depth, GeomPrompt-Recovery and GeomPrompt ("GeomPrompt", authors' code kja7/geomprompt,
MIT). Every route runs on every frame of the stream
(:func:`~geomprompt.evaluation.routed.routes.run_routes`); each policy's mIoU is then that
of one confusion matrix over the whole stream. Writes ``OUT/stream.json`` (the table, the
routing and health confusion matrices, the latency, one record per frame), ``OUT/stream.md``
and ``OUT/stream.png`` (per-frame route and mIoU).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.evaluation.routed.config import StreamEvalConfig
from geomprompt.evaluation.routed.routes import load_routing, start_command, stream_of

__all__ = ["ROW_LABELS", "run_stream_eval", "stream_markdown"]

#: Rows of the stream table, in order.
ROW_LABELS = {
    "always-sensor": "always sensor depth",
    "always-recovery": "always GeomPrompt-Recovery",
    "always-geomprompt": "always GeomPrompt",
    "auto": "auto (router)",
    "auto-stats": "auto, statistics only",
    "auto-head": "auto, learned health head",
    "auto-hysteresis": "auto with hysteresis (video)",
    "oracle": "oracle (best route per frame, in hindsight)",
}


def _frame_records(frames, health, routes, oracle) -> list[dict[str, Any]]:
    from geomprompt.routing.policy import ROUTES
    from geomprompt.routing.scoring import frame_miou

    out = []
    for i, cond in enumerate(frames.conditions):
        out.append(
            {
                "frame": i,
                "image": frames.names[i],
                "condition": cond.kind,
                "severity": cond.severity,
                "health": health[i].to_dict(),
                "route": ROUTES[int(routes[i])],
                "oracle": ROUTES[int(oracle[i])],
                "miou": {r: round(frame_miou(frames.cms[i, j]), 2) for j, r in enumerate(ROUTES)},
            }
        )
    return out


def _policy_rows(cfg: StreamEvalConfig, frames: Any, router: Any) -> tuple[dict, dict, Any]:
    """The stream mIoU of every policy (fixed routes, auto per estimator, hysteresis, oracle):
    ``(rows, per estimator {"health", "routing_confusion", "_health", "_routes"}, switches)``."""
    from geomprompt.routing.policy import RouteSmoother
    from geomprompt.routing.scoring import (
        fixed_mious,
        health_of_frames,
        health_scores,
        oracle_routes,
        policy_routes,
        routing_confusion,
        stream_miou,
    )

    oracle = oracle_routes(frames.cms)
    rows: dict[str, float] = fixed_mious(frames.cms)
    per_estimator: dict[str, Any] = {}
    for name in router.estimators:
        health = health_of_frames(frames, router.estimators[name])
        routes = policy_routes(health, router.policies[name])
        rows[f"auto-{name}"] = stream_miou(frames.cms, routes)
        per_estimator[name] = {
            "health": health_scores(frames, health),
            "routing_confusion": routing_confusion(oracle, routes),
            "_health": health,
            "_routes": routes,
        }
    used = per_estimator[router.estimator]
    if router.fixed is not None:  # the router chose a fixed policy: auto is that policy
        fixed = policy_routes(used["_health"], router.policy)
        used = {**used, "_routes": fixed, "routing_confusion": routing_confusion(oracle, fixed)}
        per_estimator[router.estimator] = used
    rows["auto"] = stream_miou(frames.cms, used["_routes"])
    switches = None
    if cfg.burst > 1:
        smoother = RouteSmoother(router.smoother.to_safer, router.smoother.to_riskier)
        smooth = policy_routes(used["_health"], router.policy, smoother)
        rows["auto-hysteresis"] = stream_miou(frames.cms, smooth)
        switches = {
            "auto": int((np.diff(used["_routes"]) != 0).sum()),
            "auto-hysteresis": int((np.diff(smooth) != 0).sum()),
        }
    rows["oracle"] = stream_miou(frames.cms, oracle)
    return rows, per_estimator, switches


def _summary(
    cfg: StreamEvalConfig, frames: Any, router: Any, protocol: str, n: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``stream.json``'s table, routing and health scores; and the used estimator's record."""
    from geomprompt.routing.policy import ROUTES
    from geomprompt.routing.stream import P_CLEAN, P_MISSING, SEVERITY_RANGE

    rows, per_estimator, switches = _policy_rows(cfg, frames, router)
    used = per_estimator[router.estimator]
    fixed_best = max(rows[f"always-{r}"] for r in ROUTES)
    gap = rows["oracle"] - fixed_best
    result: dict[str, Any] = {
        "segmenter": cfg.segmenter,
        "data": str(cfg.data),
        "split": cfg.split,
        "frames": n,
        "protocol": protocol,
        "seed": cfg.seed,
        "burst": cfg.burst,
        "stream": {"p_clean": P_CLEAN, "p_missing": P_MISSING, "severity": list(SEVERITY_RANGE)},
        "conditions": _condition_counts(frames.conditions),
        "miou": {k: round(v, 2) for k, v in rows.items()},
        "estimator": router.estimator,
        "chosen": router.chosen,
        "auto_minus_best_fixed": round(rows["auto"] - fixed_best, 2),
        "gap_closed": round((rows["auto"] - fixed_best) / gap, 3) if gap > 1e-9 else None,
        "route_share": {
            r: round(float((used["_routes"] == i).mean()), 3) for i, r in enumerate(ROUTES)
        },
        "routing_confusion": used["routing_confusion"],
        "routing_confusion_axes": "rows: oracle route, columns: auto route; order "
        + ", ".join(ROUTES),
        "route_switches": switches,
        "health": {k: v["health"] for k, v in per_estimator.items()},
        "router": str(cfg.router) if cfg.router else "default rules (no --router)",
        "seconds_per_route": frames.seconds,
    }
    return result, used


def _latency(cfg: StreamEvalConfig, mods: Any, router: Any) -> dict[str, Any]:
    """The health check's cost next to this GeomPrompt's and the paper's ViT-S/16's."""
    from geomprompt import checks
    from geomprompt.evaluation.routed import latency

    size = checks.hw(cfg, "latency_size")
    return {
        "checkpoint_geomprompt": latency.health_latency(
            size, prompt=mods.prompt, router=router, device=mods.device, runs=5
        ),
        "paper_geomprompt": latency.health_latency(size, router=router, device=mods.device, runs=5),
    }


def run_stream_eval(cfg: StreamEvalConfig) -> dict[str, Any]:
    """Run the stream evaluation ``cfg`` describes and write its files; returns
    ``stream.json``'s content."""
    if cfg.sequences is not None:  # the per-kind table of a sequence folder's own failures
        from geomprompt.evaluation.routed.sequences import run_sequence_eval

        return run_sequence_eval(cfg)
    from geomprompt.config import write_config
    from geomprompt.data import RGBDDataset
    from geomprompt.extras import figures_available
    from geomprompt.routing.router import load_router
    from geomprompt.routing.scoring import oracle_routes
    from geomprompt.utils import atomic_write, write_json

    start = start_command(cfg, "stream-eval")
    draw = cfg.figure and figures_available("geomprompt stream-eval")
    router = load_router(cfg.router)
    mods = load_routing(cfg)
    dataset = RGBDDataset(cfg.data, cfg.split)
    images = list(range(len(dataset)))[: cfg.max_images] * cfg.passes
    frames = stream_of(cfg, mods, dataset, images)
    result, used = _summary(cfg, frames, router, mods.protocol.name, len(images))
    if cfg.latency:
        result["latency"] = _latency(cfg, mods, router)
    result["seconds"] = round(time.time() - start, 1)
    oracle = oracle_routes(frames.cms)
    result["frames_detail"] = _frame_records(frames, used["_health"], used["_routes"], oracle)
    out = Path(cfg.out)
    write_json(out / "stream.json", result)
    text = stream_markdown(result) + "\n"
    atomic_write(out / "stream.md", lambda p: p.write_text(text))
    if draw:
        from geomprompt.reports.stream_figure import stream_figure

        stream_figure(result, out / "stream.png")
    write_config(cfg, out / "config.yaml")
    return result


def _condition_counts(conditions) -> dict[str, int]:
    counts: dict[str, int] = {}
    for c in conditions:
        counts[c.kind] = counts.get(c.kind, 0) + 1
    return counts


def _chosen_words(chosen: str | None) -> str:
    """What ``chosen`` (``fitted:<estimator>`` / ``always-<route>``) means, in words."""
    if chosen is None:
        return "the router's fitted policy"
    if chosen.startswith("fitted:"):
        return f"the thresholds fitted for the {chosen.split(':', 1)[1]} health estimate ({chosen})"
    return f"a fixed policy: {ROW_LABELS.get(chosen, chosen)} ({chosen})"


def stream_markdown(result: dict[str, Any]) -> str:
    """The stream table, the routing confusion, the health scores and the latency (Markdown)."""
    if result.get("mode") == "sequences":
        from geomprompt.evaluation.routed.sequences import sequences_markdown

        return sequences_markdown(result)
    from geomprompt.routing.policy import ROUTES

    lines = [
        f"Mixed-failure stream: {result['segmenter']}, {result['frames']} frames of "
        f"{result['data']} ({result['split']}), protocol {result['protocol']}, seed "
        f"{result['seed']}, burst {result['burst']:g}; mIoU over one confusion matrix.",
        "",
        "| policy | mIoU |",
        "|---|---|",
    ]
    for key, label in ROW_LABELS.items():
        if key in result["miou"]:
            lines.append(f"| {label} | {result['miou'][key]:.2f} |")
    closed = result["gap_closed"]
    lines += [
        "",
        f"auto follows {_chosen_words(result.get('chosen'))}.",
        "",
        f"auto - best fixed policy: {result['auto_minus_best_fixed']:+.2f} mIoU; share of the "
        f"gap to the oracle closed: {'–' if closed is None else f'{100 * closed:.0f}%'}.",
        "",
        "Routing confusion (rows: oracle, columns: auto):",
        "",
        "| oracle \\ auto | " + " | ".join(ROUTES) + " |",
        "|---" * (len(ROUTES) + 1) + "|",
    ]
    for route, row in zip(ROUTES, result["routing_confusion"]):
        lines.append(f"| {route} | " + " | ".join(str(v) for v in row) + " |")
    lines += ["", "| health estimator | 3-way accuracy | kind accuracy | severity MAE |"]
    lines.append("|---|---|---|---|")
    for name, h in result["health"].items():
        mae = "–" if h["severity_mae"] is None else f"{h['severity_mae']:.3f}"
        lines.append(
            f"| {name} | {h['accuracy_3way']:.1f}% ({h['frames_3way']} frames) | "
            f"{h['kind_accuracy']:.1f}% | {mae} |"
        )
    if "latency" in result:
        lines += ["", "| GeomPrompt model | health check (ms) | GeomPrompt (ms) | ratio |"]
        lines.append("|---|---|---|---|")
        what = {"checkpoint_geomprompt": "this GeomPrompt", "paper_geomprompt": "paper ViT-S/16"}
        for key, lat in result["latency"].items():
            lines.append(
                f"| {what.get(key, key)}: {lat['prompt_model']} | {lat['health_check_ms']:.2f} | "
                f"{lat['geomprompt_ms']:.1f} | {100 * lat['ratio']:.2f}% |"
            )
    return "\n".join(lines)

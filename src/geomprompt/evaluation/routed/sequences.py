"""``geomprompt stream-eval --sequences DIR``: routing on sequences' temporally correlated failures.

The folder is one written by ``geomprompt synth --sequences`` (its ``sequences.json`` says each
frame's depth state). Every frame of the chosen split's sequences gets the depth its stream
carried: dropped -> no depth (the sensor route sees an all-zero map, the health check sees no
depth), degraded -> ``geomprompt.corrupt`` of the clean 8-bit map with the frame's kind,
severity and seed, ok -> the clean 8-bit map. Every route runs on every frame
(:func:`~geomprompt.evaluation.routed.routes.run_routes`); per depth state and kind the table
then gives the mIoU (one confusion matrix over the group's frames) of always-sensor,
always-Recovery, always-GeomPrompt, auto frame by frame, auto with the video hysteresis (its
state reset at each sequence's start), and the oracle, with the route switches of both autos.
Writes ``OUT/stream.json`` and ``OUT/stream.md``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.evaluation.routed.config import StreamEvalConfig

__all__ = [
    "GROUP_ORDER",
    "read_sequences",
    "run_sequence_eval",
    "sequence_frames",
    "sequence_stream",
    "sequences_markdown",
]

#: Columns of the table: policy key -> header.
COLUMNS = {
    "always-sensor": "sensor",
    "always-recovery": "Recovery",
    "always-geomprompt": "GeomPrompt",
    "auto": "auto",
    "auto-hysteresis": "auto + hysteresis",
    "oracle": "oracle",
}


def _groups() -> tuple[str, ...]:
    from geomprompt.corruptions import CORRUPTIONS

    return ("clean", "dropped", *CORRUPTIONS, "all")


#: Rows of the table, in order (those without frames are left out).
GROUP_ORDER: tuple[str, ...] = _groups()


def read_sequences(root: str | os.PathLike) -> dict[str, Any]:
    """``root/sequences.json`` (written by ``geomprompt synth --sequences``), checked."""
    from geomprompt.data.synth.sequences import SEQUENCES_FILE, SEQUENCES_FORMAT

    path = Path(root) / SEQUENCES_FILE
    if not path.is_file():
        raise FileNotFoundError(
            f"--sequences {root}: no {SEQUENCES_FILE} there; write a sequence folder with "
            "`geomprompt synth --sequences N --out DIR`"
        )
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--sequences {path} is not valid JSON: {err}") from None
    if not isinstance(meta, dict) or meta.get("format") != SEQUENCES_FORMAT:
        raise ValueError(
            f"--sequences {path} is not a {SEQUENCES_FORMAT} file (written by `geomprompt synth "
            "--sequences`)"
        )
    return meta


def sequence_frames(
    meta: dict[str, Any], split: str, root: str
) -> list[tuple[int, dict[str, Any]]]:
    """``(sequence number, frame record)`` of every frame of ``split``'s sequences, in order."""
    chosen = [s for s in meta["sequences"] if s.get("split") == split]
    if not chosen:
        splits = sorted({str(s.get("split")) for s in meta["sequences"]})
        raise ValueError(
            f"--split {split}: --sequences {root} has no sequence in it (its splits: "
            f"{', '.join(splits)})"
        )
    return [(k, f) for k, s in enumerate(chosen) for f in s["frames"]]


def _condition(depth: dict[str, Any]):
    """The stream :class:`~geomprompt.routing.stream.Condition` of a frame's depth record."""
    from geomprompt.routing.stream import Condition

    if depth["state"] == "dropped":
        return Condition("missing", 1.0)
    if depth["state"] == "degraded":
        return Condition(str(depth["kind"]), float(depth["severity"]))
    return Condition("clean")


def _group_of(depth: dict[str, Any]) -> str:
    return {"ok": "clean", "dropped": "dropped"}.get(depth["state"]) or str(depth["kind"])


def sequence_stream(cfg: StreamEvalConfig, mods: Any, root: str, frames: list) -> Any:
    """Every route on every frame of ``frames`` (:func:`sequence_frames`), each with the depth
    its stream carried: a :class:`~geomprompt.routing.stream.StreamFrames` whose ``depths`` are
    ``None`` for dropped frames and whose conditions say each frame's state."""
    from geomprompt.data import RGBDDataset
    from geomprompt.data.synth.failures import streamed_depth_u8
    from geomprompt.evaluation.routed.routes import stream_of
    from geomprompt.routing.stream import Condition

    dataset = RGBDDataset(root, cfg.split)
    where = {name: i for i, name in enumerate(dataset.names)}
    missing = [f["stem"] for _, f in frames if f["stem"] not in where]
    if missing:
        raise ValueError(
            f"--sequences {root}: {len(missing)} frame(s) of sequences.json are not in "
            f"{cfg.split}.txt (e.g. {missing[0]}); write the folder again with `geomprompt synth`"
        )
    state_of = {where[f["stem"]]: f["depth"] for _, f in frames}

    def depth_fn(depth: np.ndarray, index: int) -> np.ndarray:
        streamed = streamed_depth_u8(depth, state_of[index])
        return np.zeros_like(depth) if streamed is None else streamed

    dataset.depth_fn = depth_fn
    images = [where[f["stem"]] for _, f in frames][: cfg.max_images]
    # the dataset already gives each frame its streamed depth: "clean" passes it on as it is
    stream = stream_of(cfg, mods, dataset, images, [Condition("clean")] * len(images))
    stream.conditions = [_condition(f["depth"]) for _, f in frames[: len(images)]]
    for i, (_, f) in enumerate(frames[: len(images)]):
        if f["depth"]["state"] == "dropped":
            stream.depths[i] = None  # no depth message: the health check sees no depth
    return stream


def _routes(stream: Any, router: Any, sequence: np.ndarray) -> dict[str, np.ndarray]:
    """Route index per frame: auto frame by frame, with the hysteresis (reset per sequence),
    and the oracle."""
    from geomprompt.routing.policy import RouteSmoother
    from geomprompt.routing.scoring import health_of_frames, oracle_routes, policy_routes

    health = health_of_frames(stream, router.estimators[router.estimator])
    policy = router.policy
    smoother = RouteSmoother(router.smoother.to_safer, router.smoother.to_riskier)
    smooth = np.zeros(len(health), np.int64)
    for k in np.unique(sequence):
        mine = np.flatnonzero(sequence == k)
        smooth[mine] = policy_routes([health[i] for i in mine], policy, smoother)
    return {
        "auto": policy_routes(health, policy),
        "auto-hysteresis": smooth,
        "oracle": oracle_routes(stream.cms),
        "_health": health,
    }


def _table(stream: Any, routes: dict, groups: np.ndarray, sequence: np.ndarray) -> dict:
    """Per group: frames, each policy's mIoU and the route switches of the two autos."""
    from geomprompt.routing.scoring import fixed_mious, stream_miou

    cont = np.r_[False, sequence[1:] == sequence[:-1]]  # frame continues its sequence
    table: dict[str, Any] = {}
    for group in GROUP_ORDER:
        mask = np.ones(len(groups), bool) if group == "all" else groups == group
        if not mask.any():
            continue
        cms = stream.cms[mask]
        miou = fixed_mious(cms)
        for key in ("auto", "auto-hysteresis", "oracle"):
            miou[key] = stream_miou(cms, routes[key][mask])
        switches = {}
        for key in ("auto", "auto-hysteresis"):
            r = routes[key]
            changed = cont & np.r_[False, r[1:] != r[:-1]]
            switches[key] = int((changed & mask).sum())
        table[group] = {
            "frames": int(mask.sum()),
            "miou": {k: round(float(miou[k]), 2) for k in COLUMNS},
            "hysteresis_minus_auto": round(float(miou["auto-hysteresis"] - miou["auto"]), 2),
            "switches": switches,
        }
    return table


def _frame_records(stream: Any, frames: list, routes: dict) -> list[dict[str, Any]]:
    from geomprompt.routing.policy import ROUTES
    from geomprompt.routing.scoring import frame_miou

    out = []
    for i, (k, f) in enumerate(frames[: len(stream.cms)]):
        out.append(
            {
                "stem": f["stem"],
                "sequence": int(k),
                "stamp_ns": f["stamp_ns"],
                "depth": f["depth"],
                "health": routes["_health"][i].to_dict(),
                "route": ROUTES[int(routes["auto"][i])],
                "route_hysteresis": ROUTES[int(routes["auto-hysteresis"][i])],
                "oracle": ROUTES[int(routes["oracle"][i])],
                "miou": {r: round(frame_miou(stream.cms[i, j]), 2) for j, r in enumerate(ROUTES)},
            }
        )
    return out


def run_sequence_eval(cfg: StreamEvalConfig) -> dict[str, Any]:
    """Run ``stream-eval --sequences`` as ``cfg`` describes and write ``OUT/stream.json`` and
    ``OUT/stream.md``; returns ``stream.json``'s content."""
    from geomprompt.config import write_config
    from geomprompt.evaluation.routed.routes import load_routing, start_command
    from geomprompt.routing.router import load_router
    from geomprompt.routing.scoring import health_scores
    from geomprompt.utils import atomic_write, write_json

    start = start_command(cfg, "stream-eval")
    root = str(cfg.sequences)
    meta = read_sequences(root)
    frames = sequence_frames(meta, cfg.split, root)
    router = load_router(cfg.router)
    mods = load_routing(cfg)
    stream = sequence_stream(cfg, mods, root, frames)
    n = len(stream.cms)
    sequence = np.array([k for k, _ in frames[:n]], np.int64)
    groups = np.array([_group_of(f["depth"]) for _, f in frames[:n]])
    routes = _routes(stream, router, sequence)
    result: dict[str, Any] = {
        "mode": "sequences",
        "segmenter": cfg.segmenter,
        "sequences": root,
        "split": cfg.split,
        "sequence_count": int(len(np.unique(sequence))),
        "frames": n,
        "fps": meta.get("fps"),
        "protocol": mods.protocol.name,
        "router": str(cfg.router) if cfg.router else "default rules (no --router)",
        "estimator": router.estimator,
        "smoothing": {
            "to_safer": router.smoother.to_safer,
            "to_riskier": router.smoother.to_riskier,
        },
        "kinds": _table(stream, routes, groups, sequence),
        "health": health_scores(stream, routes["_health"]),
        "seconds_per_route": stream.seconds,
        "seconds": round(time.time() - start, 1),
        "frames_detail": _frame_records(stream, frames, routes),
    }
    out = Path(cfg.out)
    write_json(out / "stream.json", result)
    text = sequences_markdown(result) + "\n"
    atomic_write(out / "stream.md", lambda p: p.write_text(text))
    write_config(cfg, out / "config.yaml")
    return result


def sequences_markdown(result: dict[str, Any]) -> str:
    """The per-kind table of ``stream-eval --sequences`` (Markdown)."""
    s = result["smoothing"]
    head = ["depth", "frames", *COLUMNS.values(), "hysteresis - auto", "switches auto",
            "switches hysteresis"]  # fmt: skip
    lines = [
        f"Depth failures on sequences: {result['segmenter']}, {result['frames']} frames of "
        f"{result['sequence_count']} sequence(s) in {result['sequences']} ({result['split']}), "
        f"protocol {result['protocol']}, router: {result['router']} (hysteresis: a route with "
        f"less sensor use after {s['to_safer']} frames asking for it, at once when no depth "
        f"came; back after {s['to_riskier']}). mIoU over one confusion matrix per row.",
        "",
        "| " + " | ".join(head) + " |",
        "|---" * len(head) + "|",
    ]
    for group, row in result["kinds"].items():
        cells = [group, str(row["frames"])] + [f"{row['miou'][k]:.2f}" for k in COLUMNS]
        cells += [f"{row['hysteresis_minus_auto']:+.2f}", str(row["switches"]["auto"])]
        cells.append(str(row["switches"]["auto-hysteresis"]))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)

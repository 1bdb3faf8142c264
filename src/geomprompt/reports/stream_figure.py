"""The stream figure: per-frame condition, route and mIoU over a mixed-failure stream
(matplotlib, Agg backend; the style of :mod:`geomprompt.reports.figures`)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.routing.overlay import ROUTE_COLOURS

__all__ = ["stream_figure"]


def _rgb01(c: tuple[int, int, int]) -> tuple[float, float, float]:
    return tuple(v / 255.0 for v in c)  # type: ignore[return-value]


def stream_figure(
    results: Mapping[str, Any] | Sequence[Mapping[str, Any]], path: str | os.PathLike
) -> Path:
    """One panel per stream result (``stream.json``'s content): the frame mIoU of the route
    auto took (line) and of the oracle's (grey), over strips of the true condition and of the
    route taken."""
    from geomprompt.reports.figures import _pyplot, _save
    from geomprompt.routing.health import KINDS

    items = [results] if isinstance(results, Mapping) else list(results)
    plt = _pyplot()
    fig, axes = plt.subplots(len(items), 1, figsize=(11, 3.0 * len(items)), squeeze=False)
    cmap = plt.get_cmap("Pastel2")  # pale: the route strip keeps the saturated colours
    kind_colour = {k: cmap(i % 8) for i, k in enumerate(KINDS[2:])}
    kind_colour["clean"], kind_colour["missing"] = (0.85, 0.85, 0.85, 1.0), (0.1, 0.1, 0.1, 1.0)
    for ax, res in zip(axes[:, 0], items):
        frames = res["frames_detail"]
        x = np.arange(len(frames))
        taken = [f["miou"][f["route"]] for f in frames]
        best = [f["miou"][f["oracle"]] for f in frames]
        ax.plot(x, best, color="0.6", lw=1, label="oracle route")
        ax.plot(x, taken, color="k", lw=1.2, label="auto route")
        for i, f in enumerate(frames):
            ax.bar(i, 6, bottom=-14, width=1.0, color=kind_colour[f["condition"]], lw=0)
            ax.bar(i, 6, bottom=-7, width=1.0, color=_rgb01(ROUTE_COLOURS[f["route"]]), lw=0)
        ax.set_ylim(-15, 100)
        ax.set_xlim(-0.5, len(frames) - 0.5)
        ax.set_ylabel("frame mIoU (%)")
        ax.set_yticks([-11, -4, 0, 25, 50, 75, 100])
        ax.set_yticklabels(["condition", "route", "0", "25", "50", "75", "100"], fontsize=7)
        miou = res["miou"]
        ax.set_title(
            f"{res['segmenter']}: auto {miou['auto']:.1f}, best fixed "
            f"{max(miou[k] for k in miou if k.startswith('always-')):.1f}, oracle "
            f"{miou['oracle']:.1f} mIoU over the stream",
            fontsize=9,
        )
        handles = [plt.Rectangle((0, 0), 1, 1, color=_rgb01(c)) for c in ROUTE_COLOURS.values()]
        present = sorted({f["condition"] for f in frames}, key=KINDS.index)
        handles += [plt.Rectangle((0, 0), 1, 1, color=kind_colour[k]) for k in present]
        lines = ax.get_legend_handles_labels()
        ax.legend(
            lines[0] + handles,
            lines[1] + [f"route: {r}" for r in ROUTE_COLOURS] + present,
            fontsize=6,
            ncol=4,
            loc="upper right",
        )
    axes[-1, 0].set_xlabel("frame")
    return _save(fig, path)

"""What each panel of the page shows, as plain arrays and text (no Gradio here).

:func:`explore_view` is the frame explorer's one update and :func:`stream_view` the stream
player's; both turn a bad input into a message (``status``) instead of an exception, so the page
never shows a stack trace. ``summary`` is the JSON-ready gist of an update (route, verdict,
mIoU, latency, messages), also what the app's API returns for scripts and tests.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from geomprompt.app import render
from geomprompt.app.explorer import MISSING, Explorer, Outcome, Setting
from geomprompt.app.inputs import Frame, InputError, dataset_frame, upload_frame
from geomprompt.app.models import ROUTE_PANELS
from geomprompt.app.player import StreamPlayer

__all__ = ["DEPTH_PANELS", "SOURCES", "View", "explore_view", "stream_view"]

#: The explorer's frame sources.
SOURCES = ("test frame", "upload")
#: The depth-like panels, in the page's order.
DEPTH_PANELS = (
    "sensor depth",
    "corrupted depth",
    "Recovery's repaired depth",
    "GeomPrompt's prompt",
)


@dataclass
class View:
    """One update of a tab: ``images`` (panel name -> ``(H,W,3)`` uint8 or ``None``),
    ``text`` (panel name -> Markdown), ``status`` (the messages, Markdown; empty when none)
    and ``summary`` (JSON-ready)."""

    images: dict[str, np.ndarray | None] = field(default_factory=dict)
    text: dict[str, str] = field(default_factory=dict)
    status: str = ""
    summary: dict[str, Any] = field(default_factory=dict)


def _failed(message: str, images: tuple[str, ...]) -> View:
    return View(dict.fromkeys(images), {}, f"**{message}**", {"error": message})


def _frame(explorer: Explorer, source: str, choice: Any, colour: Any, depth: Any,
           depth_format: str | None = None) -> Frame:  # fmt: skip
    if source == "upload":
        return upload_frame(colour, depth, depth_format)
    if source != "test frame":
        raise InputError(f"frame source {source!r}: choose {' or '.join(SOURCES)}")
    return dataset_frame(explorer.models.dataset, choice)


def explore_view(
    explorer: Explorer,
    source: str,
    choice: Any,
    colour: Any,
    depth: Any,
    corruption: str,
    severity: float,
    depth_format: str | None = "auto",
    first: bool = False,
) -> View:
    """The explorer's panels for one setting: the depth panels (:data:`DEPTH_PANELS`), the
    four segmentations (:data:`~geomprompt.app.models.ROUTE_PANELS`), the verdict and the
    latency.

    Args:
        source: ``"test frame"`` (``choice`` names it) or ``"upload"`` (``colour`` and
            optional ``depth`` are the uploaded files' paths).
        corruption, severity: the :class:`~geomprompt.app.explorer.Setting`.
        depth_format: how the uploaded depth stores depth
            (:data:`geomprompt.depth_formats.FORMATS`; ``"auto"``: as ``predict`` reads it).
        first: a new setting shows the router's choice alone (its panels; the others
            ``None``), the quickest view; ``summary["complete"]`` says which it is.
    """
    t0 = time.perf_counter()
    panels = (*DEPTH_PANELS, *ROUTE_PANELS)
    try:
        setting = Setting(str(corruption), float(severity or 0))
        fmt = None if depth_format in (None, "", "auto") else str(depth_format)
        frame = _frame(explorer, source, choice, colour, depth, fmt)
        outcome, cached = explorer.outcome(frame, setting, first=first)
    except ValueError as err:  # InputError, a bad setting, a frame the dataset cannot read
        return _failed(str(err), panels)
    t1 = time.perf_counter()
    images = _explorer_images(frame, outcome, explorer.models.class_names)
    render_ms = (time.perf_counter() - t1) * 1e3
    update_ms = (time.perf_counter() - t0) * 1e3
    notes = outcome.notes
    if not outcome.complete:
        notes = [*notes, "the router's choice is shown; the other routes are being computed"]
    status = "\n".join(f"- {n}" for n in notes)
    return View(
        images,
        {
            "verdict": render.verdict_markdown(outcome, _caption(frame, setting)),
            "latency": render.latency_markdown(outcome.timings_ms, cached, render_ms),
        },
        status,
        _summary(frame, outcome, cached, update_ms),
    )


def _caption(frame: Frame, setting: Setting) -> str:
    """``Frame NAME, hole at severity 0.90`` (or ``missing depth``)."""
    what = (
        "missing depth"
        if setting.corruption == MISSING
        else f"{setting.corruption} at severity {setting.severity:.2f}"
    )
    return f"Frame {frame.name}, {what}"


def _explorer_images(frame: Frame, outcome: Outcome, names: list[str]) -> dict[str, Any]:
    hw = frame.rgb.shape[:2]
    images = {
        DEPTH_PANELS[0]: render.depth_image(outcome.sensor_depth, hw),
        DEPTH_PANELS[1]: render.depth_image(outcome.corrupted, hw),
    }
    for panel, route in zip(DEPTH_PANELS[2:], ("recovery", "geomprompt")):
        prompt = outcome.prompts.get(route)  # None: not computed yet
        images[panel] = None if prompt is None else render.depth_image(prompt, hw)
    for route in ROUTE_PANELS:
        labels = outcome.labels.get(route)
        images[route] = (
            None if labels is None else render.segmentation_image(frame.rgb, labels, names)
        )
    return images


def _summary(frame: Frame, outcome: Outcome, cached: bool, update_ms: float) -> dict[str, Any]:
    h = (outcome.health or {}).get("health", {})
    return {
        "frame": frame.name,
        "size": list(frame.rgb.shape[:2]),
        "route": outcome.route,
        "verdict": h.get("verdict"),
        "kind": h.get("kind"),
        "severity": h.get("severity"),
        "expected_miou": (outcome.health or {}).get("expected_miou"),
        "miou": outcome.miou,
        "complete": outcome.complete,
        "same_as_auto": {
            r: bool(np.array_equal(labels, outcome.labels["auto"]))
            for r, labels in outcome.labels.items()
        },
        "timings_ms": outcome.timings_ms,
        "update_ms": round(update_ms, 1),
        "cached": cached,
        "notes": outcome.notes,
    }


#: The stream player's image panels.
STREAM_PANELS = ("frame", "timeline")


def stream_view(player: StreamPlayer, index: Any) -> View:
    """The player at frame ``index``: the frame (colour, corrupted depth, auto's segmentation
    side by side), the timeline of routes, the running mIoU of each policy."""
    try:
        step = player.step(int(index or 0))
    except (ValueError, TypeError) as err:
        return _failed(str(err), STREAM_PANELS)
    names = player.explorer.models.class_names
    o = step.outcome
    rgb = step.frame.rgb
    seg = render.segmentation_image(rgb, o.labels["auto"], names)
    shown = render.enlarged(rgb, render.display_scale(rgb.shape[:2]))
    video = np.concatenate([shown, render.depth_image(o.corrupted, rgb.shape[:2]), seg], axis=1)
    width = max(640, video.shape[1])
    timeline = render.timeline_image(step.routes, step.index, width, player.conditions)
    images = {"frame": video, "timeline": timeline}
    rows = [f"| {render.ROUTE_NAMES[k.removeprefix('always-')]}"
            f"{'' if k == 'auto' else ' (always)'} | {v:.1f} |"
            for k, v in step.running_miou.items()]  # fmt: skip
    caption = (
        f"Frame {step.index + 1} of {len(player)}: {step.frame.name}, "
        f"{player.describe(step.index)}; auto took **{render.ROUTE_NAMES[o.route]}**"
    )
    table = "\n".join(
        [caption, "", f"| policy | mIoU over frames 1..{step.index + 1} |", "|---|---|", *rows]
    )
    summary = {
        "index": step.index,
        "frames": len(player),
        "condition": {"kind": step.condition.kind, "severity": step.condition.severity},
        "route": o.route,
        "routes": step.routes,
        "running_miou": step.running_miou,
    }
    return View(images, {"miou": table}, "", summary)

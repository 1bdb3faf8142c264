"""The app's images and text: colour-mapped depth, segmentations with their legend, the
stream's timeline, and the Markdown of the verdict, the scores and the latency."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "ROUTE_COLOURS",
    "ROUTE_NAMES",
    "SHOWN_HEIGHT",
    "depth_image",
    "display_scale",
    "enlarged",
    "latency_markdown",
    "segmentation_image",
    "timeline_image",
    "verdict_markdown",
]

#: How the page names each route.
ROUTE_NAMES = {
    "sensor": "sensor depth",
    "recovery": "GeomPrompt-Recovery",
    "geomprompt": "GeomPrompt",
    "auto": "auto (router)",
}
#: Each route's colour on the timeline (RGB).
ROUTE_COLOURS = {
    "sensor": (52, 120, 200),
    "recovery": (235, 150, 40),
    "geomprompt": (60, 170, 80),
}
_NOT_YET = (210, 210, 210)


#: Frames shorter than this are shown enlarged by a whole factor (pixels kept sharp).
SHOWN_HEIGHT = 240


def display_scale(hw: tuple[int, int]) -> int:
    """The whole factor a frame of ``hw`` is shown enlarged by (1 for 240 px and taller)."""
    return max(1, SHOWN_HEIGHT // max(1, int(hw[0])))


def enlarged(image: np.ndarray, scale: int) -> np.ndarray:
    """``(H,W,...)`` -> ``(scale*H, scale*W, ...)``, each pixel repeated (no new values)."""
    if scale == 1:
        return image
    return np.repeat(np.repeat(image, scale, axis=0), scale, axis=1)


def depth_image(depth: np.ndarray | None, hw: tuple[int, int]) -> np.ndarray:
    """``(H,W)`` uint8 depth (near = 0; 0 also where depth is missing) -> ``(sH,sW,3)`` uint8
    RGB (inferno: black near / missing, yellow far; ``s``: :func:`display_scale`); ``None`` -> a
    grey image."""
    import cv2

    s = display_scale(hw)
    if depth is None:
        return np.full((s * hw[0], s * hw[1], 3), 128, np.uint8)
    coloured = cv2.applyColorMap(np.ascontiguousarray(depth), cv2.COLORMAP_INFERNO)[..., ::-1]
    return enlarged(np.ascontiguousarray(coloured), s)


def segmentation_image(rgb: np.ndarray, labels: np.ndarray, class_names: list[str]) -> np.ndarray:
    """``(H,W,3)`` image and ``(H,W)`` classes -> ``(sH,sW+170,3)`` the image blended with the
    class colours and the legend of the classes present
    (:func:`geomprompt.predict.overlay.colour_overlay`; ``s``: :func:`display_scale`)."""
    from geomprompt.predict.overlay import colour_overlay

    s = display_scale(rgb.shape[:2])
    return colour_overlay(
        enlarged(rgb, s), enlarged(labels.astype(np.int64), s), class_names, alpha=0.6
    )


def timeline_image(
    routes: list[str | None],
    current: int,
    width: int = 640,
    conditions: list[Any] | None = None,
    height: int = 30,
) -> np.ndarray:
    """The stream at a glance, one column per frame: the route auto chose (grey: not played
    yet), the current frame framed in black; under it the depth's condition (``conditions``:
    :class:`~geomprompt.routing.stream.Condition`; white clean, darker with the severity,
    black missing); then the colour key. ``(2*height + 18, width, 3)`` uint8 RGB."""
    import cv2

    n = max(1, len(routes))
    strip = np.full((2, n, 3), 255, np.uint8)
    for i, route in enumerate(routes):
        strip[0, i] = ROUTE_COLOURS.get(route, _NOT_YET) if route else _NOT_YET
    for i, c in enumerate(conditions or []):
        grey = 255 if c.kind == "clean" else 0 if c.kind == "missing" else 220 - 160 * c.severity
        strip[1, i] = int(grey)
    strip = cv2.resize(strip, (width, 2 * height), interpolation=cv2.INTER_NEAREST)
    if conditions is None:
        strip = strip[:height]
    if 0 <= current < n:
        x0, x1 = int(current * width / n), max(int((current + 1) * width / n) - 1, 0)
        cv2.rectangle(strip, (x0, 0), (max(x0 + 1, x1), height - 1), (0, 0, 0), 2)
    key = np.full((18, width, 3), 255, np.uint8)
    x = 4
    items = [(ROUTE_NAMES[r], c) for r, c in ROUTE_COLOURS.items()]
    if conditions is not None:
        items += [("depth below: clean", (245, 245, 245)), ("corrupted", (140, 140, 140)),
                  ("missing", (0, 0, 0))]  # fmt: skip
    for text, colour in items:
        cv2.rectangle(key, (x, 4), (x + 11, 13), (120, 120, 120), 1)
        key[5:13, x + 1 : x + 11] = colour
        cv2.putText(key, text, (x + 16, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 0, 1)
        x += 30 + 8 * len(text)
    return np.concatenate([strip, key], axis=0)


def verdict_markdown(outcome: Any, caption: str = "") -> str:
    """The router's verdict, the severity it estimated, each route's expected mIoU and the
    route chosen; the frame's mIoU per route against its label (under ``caption``: which
    frame and setting)."""
    health = outcome.health or {}
    h = health.get("health", {})
    expected = health.get("expected_miou") or {}
    lines = [
        *([caption, ""] if caption else []),
        f"**Route chosen: {ROUTE_NAMES[outcome.route]}**",
        "",
        f"Verdict: **{h.get('verdict', '?')}** (looks {h.get('kind', '?')}, severity "
        f"{float(h.get('severity', 0)):.2f}; estimator {h.get('estimator', '?')}) - "
        f"{h.get('reason', '')}",
        *(["", f"Why: {health['why']}"] if health.get("why") else []),
        "",
        "| route | expected mIoU (router) | mIoU on this frame |",
        "|---|---|---|",
    ]
    for route in ("sensor", "recovery", "geomprompt", "auto"):
        exp = expected.get(route)
        got = outcome.miou.get(route)
        lines.append(
            f"| {ROUTE_NAMES[route]} | {'-' if exp is None else f'{exp:.1f}'} | "
            f"{'no label' if got is None else f'{got:.1f}'} |"
        )
    return "\n".join(lines)


def latency_markdown(timings: dict[str, float], cached: bool, render_ms: float) -> str:
    """The milliseconds of each stage of a setting (``cached``: computed by an earlier update,
    whose times are shown; 0: a result of an earlier setting reused) and of drawing it."""
    rows = [f"| {stage} | {ms:.0f} |" for stage, ms in timings.items() if stage != "total"]
    head = "from the cache: this setting was computed before" if cached else "computed now"
    total = timings.get("total", 0.0) + render_ms
    return "\n".join(
        [
            f"Latency ({head})",
            "",
            "| stage | ms |",
            "|---|---|",
            *rows,
            f"| drawing | {render_ms:.0f} |",
            f"| **total** | **{total:.0f}** |",
        ]
    )

"""The app's images and text: colour-mapped depth, segmentations with their legend, the
stream's timeline, and the Markdown of the verdict, the scores and the latency."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = [
    "ROUTE_COLOURS",
    "ROUTE_NAMES",
    "depth_image",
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


def depth_image(depth: np.ndarray | None, hw: tuple[int, int]) -> np.ndarray:
    """``(H,W)`` uint8 depth (near = 0; 0 also where depth is missing) -> ``(H,W,3)`` uint8 RGB
    (inferno: black near / missing, yellow far); ``None`` -> a grey image."""
    import cv2

    if depth is None:
        return np.full((*hw, 3), 128, np.uint8)
    return cv2.applyColorMap(np.ascontiguousarray(depth), cv2.COLORMAP_INFERNO)[..., ::-1].copy()


def segmentation_image(rgb: np.ndarray, labels: np.ndarray, class_names: list[str]) -> np.ndarray:
    """``(H,W,3)`` image and ``(H,W)`` classes -> ``(H,W+170,3)`` the image blended with the
    class colours and the legend of the classes present
    (:func:`geomprompt.predict.overlay.colour_overlay`)."""
    from geomprompt.predict.overlay import colour_overlay

    return colour_overlay(rgb, labels.astype(np.int64), class_names, alpha=0.6)


def timeline_image(
    routes: list[str | None], current: int, width: int = 640, height: int = 40
) -> np.ndarray:
    """One column per stream frame coloured by the route auto chose (grey: not played yet),
    the current frame marked: ``(height+18, width, 3)`` uint8 RGB with the colour key below."""
    import cv2

    n = max(1, len(routes))
    strip = np.full((height, n, 3), 255, np.uint8)
    for i, route in enumerate(routes):
        strip[:, i] = ROUTE_COLOURS.get(route, _NOT_YET) if route else _NOT_YET
    strip = cv2.resize(strip, (width, height), interpolation=cv2.INTER_NEAREST)
    if 0 <= current < n:
        x0, x1 = int(current * width / n), max(int((current + 1) * width / n) - 1, 0)
        cv2.rectangle(strip, (x0, 0), (max(x0 + 1, x1), height - 1), (0, 0, 0), 2)
    key = np.full((18, width, 3), 255, np.uint8)
    x = 4
    for route, colour in ROUTE_COLOURS.items():
        key[4:14, x : x + 12] = colour
        cv2.putText(key, ROUTE_NAMES[route], (x + 16, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 0, 1)
        x += 30 + 8 * len(ROUTE_NAMES[route])
    return np.concatenate([strip, key], axis=0)


def verdict_markdown(outcome: Any) -> str:
    """The router's verdict, the severity it estimated, each route's expected mIoU and the
    route chosen; the frame's mIoU per route against its label."""
    health = outcome.health or {}
    h = health.get("health", {})
    expected = health.get("expected_miou") or {}
    lines = [
        f"**Route chosen: {ROUTE_NAMES[outcome.route]}**",
        "",
        f"Verdict: **{h.get('verdict', '?')}** (looks {h.get('kind', '?')}, severity "
        f"{float(h.get('severity', 0)):.2f}; estimator {h.get('estimator', '?')}) - "
        f"{h.get('reason', '')}",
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


def latency_markdown(
    timings: dict[str, float], cached: bool, render_ms: float, update_ms: float
) -> str:
    """The milliseconds of each stage (``cached``: computed by an earlier update of the same
    setting, whose times are shown) and of this update."""
    rows = [f"| {stage} | {ms:.0f} |" for stage, ms in timings.items()]
    head = "from the cache: this setting was computed before" if cached else "computed now"
    return "\n".join(
        [
            f"Latency ({head})",
            "",
            "| stage | ms |",
            "|---|---|",
            *rows,
            f"| drawing | {render_ms:.0f} |",
            f"| **this update** | **{update_ms:.0f}** |",
        ]
    )

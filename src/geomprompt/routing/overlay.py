"""The route legend of predict's overlays: which route a frame took and why, and the route
colours."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["ROUTE_COLOURS", "route_banner"]

#: One colour per route, in predict's banner and the stream figure (RGB 0..255).
ROUTE_COLOURS: dict[str, tuple[int, int, int]] = {
    "sensor": (44, 160, 44),
    "recovery": (31, 119, 180),
    "geomprompt": (214, 39, 40),
}

_LABELS = {"sensor": "sensor depth", "recovery": "Recovery", "geomprompt": "GeomPrompt"}


def route_banner(image: np.ndarray, route: str, health: dict[str, Any] | None) -> np.ndarray:
    """``(H,W,3)`` uint8 overlay -> ``(H+28,W,3)`` with a banner on top: a swatch of the route's
    colour, the route and the depth verdict (e.g. ``route: GeomPrompt | depth missing``)."""
    import cv2

    h, w = image.shape[:2]
    banner = np.full((28, w, 3), 255, np.uint8)
    banner[5:23, 6:24] = ROUTE_COLOURS.get(route, (0, 0, 0))
    text = f"route: {_LABELS.get(route, route)}"
    if health:
        kind = health.get("kind", "")
        verdict = health.get("verdict", "")
        detail = "" if kind in ("clean", "missing") else f" ({kind} ~{health['severity']:.1f})"
        text += f" | depth {verdict}{detail}"
    cv2.putText(banner, text, (30, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return np.concatenate([banner, image], axis=0)

"""Colour overlays of a segmentation: a fixed palette, the blend and a legend of the classes."""

from __future__ import annotations

import numpy as np

__all__ = ["blend", "colour_overlay", "legend", "palette"]


def palette(k: int) -> np.ndarray:
    """``(k,3)`` uint8 distinct colours (golden-angle hues, fixed per class index)."""
    import cv2

    hues = (np.arange(k) * 137.508) % 180
    hsv = np.stack([hues, np.full(k, 200), 255 - 60 * (np.arange(k) % 3)], axis=1).astype(np.uint8)
    return cv2.cvtColor(hsv[None], cv2.COLOR_HSV2RGB)[0]


def colour_overlay(
    rgb: np.ndarray, labels: np.ndarray, class_names: list[str], alpha: float = 0.5
) -> np.ndarray:
    """The image blended with class colours, plus a legend of the classes present (most
    pixels first) on a panel at the right: ``(H,W,3) -> (H,W+170,3)`` uint8 RGB."""
    panel = legend(labels, class_names, rgb.shape[0])
    return np.concatenate([blend(rgb, labels, len(class_names), alpha), panel], axis=1)


def blend(rgb: np.ndarray, labels: np.ndarray, k: int, alpha: float = 0.5) -> np.ndarray:
    """``(H,W,3)`` uint8 RGB and ``(H,W)`` class indices < ``k`` -> ``(H,W,3)`` uint8, the
    image blended with the :func:`palette` colour of each pixel's class, pixel for pixel."""
    colours = palette(k)
    return (rgb.astype(np.float32) * (1 - alpha) + colours[labels] * alpha).astype(np.uint8)


def legend(labels: np.ndarray, class_names: list[str], height: int, width: int = 170) -> np.ndarray:
    """``(height,width,3)`` uint8 white panel: a swatch, the name and the pixel share of each
    class present in ``labels`` ``(H,W)``, most pixels first, as many as fit."""
    import cv2

    colours = palette(len(class_names))
    counts = np.bincount(labels.ravel(), minlength=len(class_names))
    present = [k for k in np.argsort(-counts) if counts[k] > 0]
    row = 18
    rows = max(1, min(len(present), (height - 4) // row))
    panel = np.full((height, width, 3), 255, np.uint8)
    for i, k in enumerate(present[:rows]):
        y = 4 + i * row
        panel[y : y + 12, 6:22] = colours[k]
        text = f"{class_names[k][:16]} {100 * counts[k] / labels.size:.0f}%"
        cv2.putText(panel, text, (28, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    return panel

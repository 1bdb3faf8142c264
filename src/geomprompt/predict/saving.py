"""Writing one :class:`~geomprompt.predict.result.PipelineResult` to files: :func:`save_result`."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from geomprompt.predict.overlay import blend, colour_overlay, legend
from geomprompt.predict.result import PipelineResult

__all__ = ["overlay_and_legend", "overlay_of", "save_result"]


def save_result(
    result: PipelineResult,
    rgb: np.ndarray,
    out_dir: str | os.PathLike,
    stem: str,
    extra: dict[str, Any] | None = None,
    write_json: bool = True,
) -> dict[str, str]:
    """Write ``<stem>_labels.png`` (value = class index + 1, the dataset convention; 0 is never
    written), ``<stem>_overlay.png``, ``<stem>_prompt.png`` and ``<stem>.json`` to ``out_dir``.

    Args:
        result: the pipeline's result for ``rgb``.
        rgb: ``(H,W,3)`` uint8, the image segmented.
        out_dir: the folder to write (created when missing).
        stem: the file names' start.
        extra: more keys for ``<stem>.json`` (e.g. the input's path).
        write_json: also write ``<stem>.json`` (the result's summary).

    Returns:
        ``{"labels", "overlay", "prompt"[, "summary"]}`` paths.
    """
    from PIL import Image

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "labels": out / f"{stem}_labels.png",
        "overlay": out / f"{stem}_overlay.png",
        "prompt": out / f"{stem}_prompt.png",
    }
    if len(result.class_names) > 254:
        raise ValueError("label PNGs hold at most 254 classes")
    Image.fromarray((result.labels + 1).astype(np.uint8)).save(paths["labels"])
    Image.fromarray(overlay_of(result, rgb)).save(paths["overlay"])
    Image.fromarray(result.prompt).save(paths["prompt"])
    if write_json:
        from geomprompt.utils import write_json as dump

        summary = {
            **(extra or {}),
            **result.summary(),
            "class_names": result.class_names,
            "label_png": "value k = class k-1 (class_names index + 1); SUN RGB-D convention",
            "files": {k: v.name for k, v in paths.items()},
        }
        paths["summary"] = dump(out / f"{stem}.json", json.loads(json.dumps(summary)))
    return {k: str(v) for k, v in paths.items()}


def overlay_of(result: PipelineResult, rgb: np.ndarray) -> np.ndarray:
    """The colour overlay, with the route in a banner when the result was routed."""
    overlay = colour_overlay(rgb, result.labels, result.class_names)
    if result.route is not None:
        from geomprompt.routing.overlay import route_banner

        overlay = route_banner(overlay, result.route, (result.health or {}).get("health"))
    return overlay


#: The width of :func:`overlay_and_legend`'s legend: the route banner's longest line fits.
LEGEND_WIDTH = 380


def overlay_and_legend(result: PipelineResult, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The overlay as a camera image and its legend apart, for recordings whose viewers lay
    the overlay over the camera: ``(H,W,3)`` the blend, pixel for pixel over ``rgb``, and
    ``(H',LEGEND_WIDTH,3)`` the classes present (with the route banner on top when routed:
    ``H' = H + 28``), both uint8 RGB."""
    panel = legend(result.labels, result.class_names, rgb.shape[0], LEGEND_WIDTH)
    if result.route is not None:
        from geomprompt.routing.overlay import route_banner

        panel = route_banner(panel, result.route, (result.health or {}).get("health"))
    return blend(rgb, result.labels, len(result.class_names)), panel

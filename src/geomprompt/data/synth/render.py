"""One synthetic RGB-D frame: sample a room, ray cast it, shade it, label it.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geomprompt.data.synth.layout import sample_scene
from geomprompt.data.synth.raycast import raycast
from geomprompt.data.synth.scene import Scene
from geomprompt.data.synth.sensor import sensor_holes
from geomprompt.data.synth.shading import shade
from geomprompt.depth_encoding import minmax8


@dataclass
class Frame:
    """A rendered frame.

    Attributes:
        rgb: sRGB image ``(H, W, 3)`` uint8.
        depth: camera-z depth in metres ``(H, W)`` float32.
        label: class labels ``(H, W)`` uint8, 0 = unlabelled, 1..K = ``SYNTH_CLASSES``.
        holes: ``(H, W)`` bool, where a depth sensor would return nothing
            (:func:`~geomprompt.data.synth.sensor.sensor_holes`), or ``None`` (a perfect render).
    """

    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    holes: np.ndarray | None = None

    @property
    def sensor_depth(self) -> np.ndarray:
        """``(H, W)`` float32 metres as a sensor reads them: :attr:`depth` with NaN holes."""
        if self.holes is None:
            return self.depth
        return np.where(self.holes, np.float32(np.nan), self.depth).astype(np.float32)


def render(scene: Scene, rng: np.random.Generator, holes: bool = True) -> Frame:
    """Ray cast and shade ``scene`` (``rng`` draws exposure and sensor noise, then the sensor's
    holes when ``holes``: drawn after the shading, so the colour does not depend on them)."""
    h, w = scene.camera.height, scene.camera.width
    hits = raycast(scene)
    rgb = shade(scene, hits, rng)
    label = scene.surf_label[hits.surf].reshape(h, w)
    depth = hits.depth.reshape(h, w)
    missing = sensor_holes(depth, hits.surf.reshape(h, w), scene, rng) if holes else None
    return Frame(rgb=rgb, depth=depth, label=label, holes=missing)


def render_random(rng: np.random.Generator, height: int, width: int, holes: bool = True) -> Frame:
    """Draw a random room from ``rng`` and render it at ``height x width`` (with the sensor's
    holes unless ``holes`` is false)."""
    return render(sample_scene(rng, height, width), rng, holes)


def depth_to_uint8(depth: np.ndarray) -> np.ndarray:
    """SUN RGB-D style 8-bit depth: per-image min-max to 0..255, near = 0 (black).

    ``(H, W)`` float metres -> ``(H, W)`` uint8: the ``minmax8`` depth encoding
    (:func:`geomprompt.depth_encoding.minmax8`), which sensor depth gets too.
    """
    return minmax8(depth)

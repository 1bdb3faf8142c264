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
from geomprompt.data.synth.shading import shade
from geomprompt.depth_encoding import minmax8


@dataclass
class Frame:
    """A rendered frame.

    Attributes:
        rgb: sRGB image ``(H, W, 3)`` uint8.
        depth: camera-z depth in metres ``(H, W)`` float32.
        label: class labels ``(H, W)`` uint8, 0 = unlabelled, 1..K = ``SYNTH_CLASSES``.
    """

    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray


def render(scene: Scene, rng: np.random.Generator) -> Frame:
    """Ray cast and shade ``scene`` (``rng`` draws exposure and sensor noise)."""
    h, w = scene.camera.height, scene.camera.width
    hits = raycast(scene)
    rgb = shade(scene, hits, rng)
    label = scene.surf_label[hits.surf].reshape(h, w)
    return Frame(rgb=rgb, depth=hits.depth.reshape(h, w), label=label)


def render_random(rng: np.random.Generator, height: int, width: int) -> Frame:
    """Draw a random room from ``rng`` and render it at ``height x width``."""
    return render(sample_scene(rng, height, width), rng)


def depth_to_uint8(depth: np.ndarray) -> np.ndarray:
    """SUN RGB-D style 8-bit depth: per-image min-max to 0..255, near = 0 (black).

    ``(H, W)`` float metres -> ``(H, W)`` uint8: the ``minmax8`` depth encoding
    (:func:`geomprompt.depth_encoding.minmax8`), which sensor depth gets too.
    """
    return minmax8(depth)

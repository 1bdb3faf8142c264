"""Where a structured-light or stereo depth sensor returns no depth on a clean frame.

Real clean depth has holes (the sample frames of TUM RGB-D 19%, SUN RGB-D 18%, NYUv2 7%); a
perfect render has none, so a health judge trained on renders alone reads real holes as a
failure. :func:`sensor_holes` marks the pixels a sensor would leave empty, by the causes seen on
Kinect-type sensors:

* range limits: nearer than :data:`NEAR_LIMIT` or farther than a far limit drawn per frame in
  :data:`FAR_RANGE` (metres);
* depth discontinuities: a band of one or two pixels on the far side of a depth edge (the
  shadow of the projector or of the second camera), in runs;
* window glass (infrared passes through it or reflects it): most of the pane, or all of it;
* shiny (metal) and dark surfaces (albedo under :data:`DARK_ALBEDO`): patches.

Patches and runs come from a smooth random field, so holes form blobs and runs, not isolated
pixels (isolated zeros are the ``dropout`` corruption's fingerprint). Everything is drawn from
the generator passed in, so a frame's holes are fixed by its seed.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

import numpy as np

from geomprompt.data.synth.scene import Scene

__all__ = ["DARK_ALBEDO", "FAR_RANGE", "NEAR_LIMIT", "sensor_holes"]

#: Depth nearer than this (metres) is out of the sensor's range.
NEAR_LIMIT = 0.3
#: The far limit of a frame (metres) is drawn uniformly in this range.
FAR_RANGE = (3.5, 7.0)
#: A surface whose mean linear albedo is below this reflects too little infrared.
DARK_ALBEDO = 0.06
#: Relative depth step between neighbours that counts as a discontinuity.
_EDGE_STEP = 0.05


def _field(rng: np.random.Generator, hw: tuple[int, int], cell: int) -> np.ndarray:
    """A smooth random field in [0, 1] of size ``hw`` (cells of about ``cell`` pixels)."""
    import cv2

    h, w = hw
    coarse = rng.random((h // cell + 2, w // cell + 2)).astype(np.float32)
    return cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC).clip(0.0, 1.0)


def _far_side_of_edges(depth: np.ndarray, width: int) -> np.ndarray:
    """``(H,W)`` bool: pixels within ``width`` of a depth discontinuity, on its far side."""
    import cv2

    edge = np.zeros(depth.shape, bool)
    for axis in (0, 1):
        a = np.take(depth, np.arange(depth.shape[axis] - 1), axis=axis)
        b = np.take(depth, np.arange(1, depth.shape[axis]), axis=axis)
        step = np.abs(a - b) > _EDGE_STEP * np.minimum(a, b)
        far_a, far_b = step & (a > b), step & (b > a)
        pad = [(0, 0), (0, 0)]
        pad[axis] = (0, 1)
        edge |= np.pad(far_a, pad)
        pad[axis] = (1, 0)
        edge |= np.pad(far_b, pad)
    if width > 1:
        edge = cv2.dilate(edge.astype(np.uint8), np.ones((width, width), np.uint8)) > 0
    return edge


def sensor_holes(
    depth: np.ndarray, surf: np.ndarray, scene: Scene, rng: np.random.Generator
) -> np.ndarray:
    """The pixels a depth sensor leaves empty on a clean frame.

    Args:
        depth: ``(H,W)`` float32 camera-z depth in metres (a perfect render).
        surf: ``(H,W)`` surface id of each pixel (:class:`~geomprompt.data.synth.scene.Scene`).
        scene: the scene (its materials say which surfaces are glass, shiny or dark).
        rng: draws the frame's far limit, hole fields and edge width.

    Returns:
        ``(H,W)`` bool, True where the sensor gives no depth.
    """
    hw = depth.shape
    far = float(rng.uniform(*FAR_RANGE))
    holes = (depth < NEAR_LIMIT) | (depth > far)
    materials = scene.surf_material[surf]
    glass = np.array([m.finish == "glass" for m in scene.materials], bool)[materials]
    shiny = np.array([m.finish == "shiny" for m in scene.materials], bool)[materials]
    dark = np.array([float(np.mean(m.color_a)) < DARK_ALBEDO for m in scene.materials], bool)
    dark = dark[materials]
    blobs = _field(rng, hw, max(4, min(hw) // 12))
    runs = _field(rng, hw, 3)
    edge_share = float(rng.uniform(0.5, 0.95))
    holes |= _far_side_of_edges(depth, int(rng.integers(1, 4))) & (runs < edge_share)
    holes |= glass & (blobs < float(rng.uniform(0.6, 1.01)))
    holes |= shiny & (blobs < float(rng.uniform(0.2, 0.6)))
    holes |= dark & (blobs < float(rng.uniform(0.3, 0.8)))
    return holes

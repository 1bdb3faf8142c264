"""Shading for the synthetic rooms: Lambertian light, contact shadows, exposure and sensor noise.

Lighting: one point light under the ceiling (inverse-square-like falloff, cosine law), a weak
directional fill (a window), a hemisphere ambient term, and soft contact shadows under and
around every standing object (an ambient-occlusion falloff from its floor footprint). Surface
normals therefore show as brightness steps between faces, but the per-object albedo draws and
auto exposure keep absolute brightness from encoding distance.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from geomprompt.data.synth.raycast import Hits
from geomprompt.data.synth.scene import Scene
from geomprompt.data.synth.textures import albedo


def surface_albedo(scene: Scene, hits: Hits) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel linear albedo, planar ``(3, N)``, and the emissive mask ``(N,)``."""
    mat = scene.surf_material[hits.surf]
    out = np.empty((3, len(mat)), np.float32)
    emissive = np.zeros(len(mat), bool)
    order = np.argsort(mat, kind="stable")
    sorted_mat = mat[order]
    cuts = np.flatnonzero(np.diff(sorted_mat)) + 1
    for group in np.split(order, cuts):
        if len(group) == 0:
            continue
        m = scene.materials[int(mat[group[0]])]
        out[:, group] = albedo(m, hits.uv[group], salt=int(mat[group[0]]))
        if m.emissive:
            emissive[group] = True
    return out, emissive


def contact_shadows(scene: Scene, hits: Hits) -> np.ndarray:
    """Ambient-occlusion factor in (0, 1] ``(N,)`` from every object's floor footprint.

    A point at horizontal distance ``r`` from a footprint (0 inside it) and height ``y`` is
    darkened by ``0.6 exp(-r / 0.12 - y / (0.3 h + 0.05))`` for an object of height ``h``;
    an object does not shadow itself.
    """
    fps = scene.footprints
    n = len(hits.depth)
    ao = np.ones(n, np.float32)
    if not fps:
        return ao
    f32 = np.float32
    h_max = max(f.height for f in fps)
    sel = np.flatnonzero(hits.point[:, 1] < 1.5 * (0.3 * h_max + 0.05))
    px, py, pz = (np.ascontiguousarray(hits.point[sel, a]) for a in range(3))
    py = np.maximum(py, 0)
    own_obj = scene.surf_obj[hits.surf[sel]]
    acc = np.ones(len(sel), f32)
    for fp in fps:
        dx = px - f32(fp.center[0])
        dz = pz - f32(fp.center[1])
        c, s = f32(np.cos(fp.yaw)), f32(np.sin(fp.yaw))
        lx = np.maximum(np.abs(c * dx - s * dz) - f32(fp.half[0]), 0)
        lz = np.maximum(np.abs(s * dx + c * dz) - f32(fp.half[1]), 0)
        arg = np.sqrt(lx * lx + lz * lz) / f32(0.12) + py / f32(0.3 * fp.height + 0.05)
        occ = f32(0.6) * np.exp(-np.minimum(arg, f32(30)))
        acc *= np.where(own_obj == fp.obj, f32(1), 1 - occ)
    ao[sel] = acc
    return ao


@lru_cache(maxsize=8)
def _vignette_r2(height: int, width: int, cx: float, cy: float) -> np.ndarray:
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float32)
    return (((xx - cx) / width) ** 2 + ((yy - cy) / height) ** 2).ravel()


@lru_cache(maxsize=1)
def _srgb_lut() -> np.ndarray:
    """Linear [0, 1] quantised to 4096 steps -> sRGB-like gamma 1/2.2, float32."""
    return (np.linspace(0, 1, 4096, dtype=np.float64) ** (1 / 2.2)).astype(np.float32)


def shade(scene: Scene, hits: Hits, rng: np.random.Generator) -> np.ndarray:
    """Render the sRGB image ``(H, W, 3)`` uint8 from the ray hits."""
    f32 = np.float32
    cam = scene.camera
    alb, emissive = surface_albedo(scene, hits)
    p = hits.point.T.copy()  # (3, N)
    nrm = hits.normal.T.copy()
    lp = scene.light_pos.astype(f32)
    lx, ly, lz = lp[0] - p[0], lp[1] - p[1], lp[2] - p[2]
    dist2 = lx * lx + ly * ly + lz * lz
    dist = np.sqrt(dist2)
    ndl = np.maximum((nrm[0] * lx + nrm[1] * ly + nrm[2] * lz) / np.maximum(dist, f32(1e-6)), 0)
    point = f32(scene.light_power * 2.0) * ndl / (1 + dist2 * f32(1 / 2.5**2))
    fd = scene.fill_dir
    fill = f32(scene.fill_power) * np.maximum(nrm[0] * fd[0] + nrm[1] * fd[1] + nrm[2] * fd[2], 0)
    ambient = f32(scene.ambient) * (f32(0.85) + f32(0.15) * nrm[1])
    ao = contact_shadows(scene, hits)
    flat = (fill + ambient) * ao
    point = point * ao
    lc = scene.light_color.astype(f32)
    light = np.stack([point * lc[c] + flat for c in range(3)])  # (3, N)
    lin = alb * light
    if emissive.any():
        lin[:, emissive] = alb[:, emissive] * (f32(1.1) + f32(0.2) * light[:, emissive])
    lum = lin[0] * f32(0.2126) + lin[1] * f32(0.7152) + lin[2] * f32(0.0722)
    k = int(0.92 * (len(lum) - 1))
    ref = float(np.partition(lum, k)[k])
    gain = rng.uniform(0.6, 0.8) / max(ref, 1e-4)
    vig = 1.0 - rng.uniform(0.1, 0.35) * _vignette_r2(cam.height, cam.width, cam.cx, cam.cy)
    lin *= (f32(gain) * vig.astype(f32))[None, :]
    q = (np.clip(lin, 0, 1) * 4095).astype(np.int32)
    srgb = _srgb_lut()[q]
    sigma = f32(rng.uniform(0.004, 0.015))
    srgb += rng.standard_normal(srgb.shape[1], dtype=f32) * sigma  # sensor (luma) noise
    out = np.clip(srgb * 255 + 0.5, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(out.T).reshape(cam.height, cam.width, 3)

"""Procedural textures: albedo from surface coordinates for each material kind.

Textures are evaluated in each surface's own metric (u, v) coordinates, so they shrink with
distance and foreshorten with slant like real surfaces (a perspective cue), and they put edges
everywhere (edges alone do not mark object boundaries). Noise comes from one fixed, tileable
value-noise bank (built once from a constant seed, so textures depend only on the material's
parameters) sampled bilinearly; per-plank and per-tile variation uses an integer hash.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from geomprompt.data.synth.scene import Material

PLAIN, STRIPES, WOOD, TILES, FABRIC, ART = range(6)
KIND_NAMES = ("plain", "stripes", "wood", "tiles", "fabric", "art")

_BANK = 128  # noise bank side (power of two: coordinates wrap with a bit mask)
_CELL = 8.0  # bank pixels per noise "cycle"


@lru_cache(maxsize=1)
def noise_bank() -> np.ndarray:
    """A tileable ``(128, 128)`` float32 noise field in [0, 1] (fixed seed, built once)."""
    rng = np.random.default_rng(0x5EED)
    white = rng.standard_normal((_BANK, _BANK))
    f = np.fft.fftfreq(_BANK)
    r2 = f[:, None] ** 2 + f[None, :] ** 2
    sigma = 1.0 / _CELL
    smooth = np.real(np.fft.ifft2(np.fft.fft2(white) * np.exp(-r2 / (2 * sigma**2))))
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    return smooth.astype(np.float32)


def noise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear value noise at continuous coordinates (about one feature per unit), in [0, 1]."""
    bank = noise_bank()
    x = x * _CELL
    y = y * _CELL
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = (x - x0).astype(np.float32)
    fy = (y - y0).astype(np.float32)
    m = _BANK - 1
    i0 = x0.astype(np.int64) & m
    j0 = y0.astype(np.int64) & m
    i1 = (i0 + 1) & m
    j1 = (j0 + 1) & m
    top = bank[j0, i0] * (1 - fx) + bank[j0, i1] * fx
    bot = bank[j1, i0] * (1 - fx) + bank[j1, i1] * fx
    return top * (1 - fy) + bot * fy


def hash01(i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic integer hash of lattice cells to [0, 1) (wrapping int64 arithmetic)."""
    with np.errstate(over="ignore"):
        h = i.astype(np.int64) * 374761393 + j.astype(np.int64) * 668265263 + salt * 362437
        h = (h ^ (h >> 13)) * 1274126177
        h = h ^ (h >> 16)
    return ((h & 0xFFFF).astype(np.float32)) / 65536.0


def _rotate(uv: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = np.cos(angle), np.sin(angle)
    return uv[:, 0] * c + uv[:, 1] * s, -uv[:, 0] * s + uv[:, 1] * c


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return a[None, :] * (1 - t[:, None]) + b[None, :] * t[:, None]


def albedo(material: Material, uv: np.ndarray, salt: int = 0) -> np.ndarray:
    """Linear RGB albedo of ``material`` at surface coordinates: ``uv (P, 2) -> (P, 3)`` in [0, 1].

    Args:
        material: the material (kind, colours, frequency, orientation, contrast, offset).
        uv: surface coordinates in metres.
        salt: extra hash salt (e.g. the surface id) so that planks/tiles differ between surfaces.
    """
    m = material
    uv = uv + m.offset[None, :]
    s, q = _rotate(uv, m.angle)
    sc = m.scale
    grain = noise(uv[:, 0] * 23.0 + 11.0, uv[:, 1] * 23.0 + 5.0) - 0.5  # fine, all kinds
    if m.kind == PLAIN:
        n = noise(uv[:, 0] * sc, uv[:, 1] * sc) - 0.5
        out = m.color_a[None, :] * (1 + 2 * m.contrast * n + 0.15 * grain)[:, None]
    elif m.kind == STRIPES:
        phase = s * sc + 0.3 * noise(q * 2.0, s * 0.5)
        stripe = np.clip((np.abs((phase % 1.0) - 0.5) - 0.22) * 12 + 0.5, 0, 1)
        out = _mix(m.color_a, m.color_b, stripe) * (1 + 0.2 * grain)[:, None]
    elif m.kind == WOOD:
        plank = np.floor(s * sc)
        jit = 0.8 + 0.4 * hash01(plank, np.floor(q * sc * 0.25 + hash01(plank, plank, 7) * 4), salt)
        warp = noise(s * 6.0, q * 0.6) * 3.0
        rings = 0.5 + 0.5 * np.sin(2 * np.pi * (s * sc * 6.0 + warp))
        seam = np.clip(np.abs((s * sc) % 1.0 - 0.5) * 2 - 0.9, 0, 1) * 6  # dark plank joints
        t = np.clip(rings * m.contrast * 2 + 0.4 * (noise(s * 30, q * 2) - 0.5) + seam, 0, 1)
        out = _mix(m.color_a, m.color_b, t) * jit[:, None]
    elif m.kind == TILES:
        cu, cv = uv[:, 0] * sc, uv[:, 1] * sc
        fu, fv = cu % 1.0, cv % 1.0
        edge = np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv))
        grout = np.clip((0.05 - edge) * 40, 0, 1)
        iu, iv = np.floor(cu), np.floor(cv)
        jit = 1 + m.contrast * (hash01(iu, iv, salt) - 0.5) * 2
        checker = ((iu + iv) % 2 == 0) & (m.contrast > 0.2)
        base = np.where(checker[:, None], m.color_a[None, :] * 0.8, m.color_a[None, :])
        tile = base * (jit + 0.1 * grain)[:, None]
        out = tile * (1 - grout[:, None]) + m.color_b[None, :] * grout[:, None]
    elif m.kind == FABRIC:
        n = noise(uv[:, 0] * sc, uv[:, 1] * sc)
        fine = noise(uv[:, 0] * 41.0 + 3.0, uv[:, 1] * 41.0 + 9.0)
        t = np.clip(m.contrast * 2 * (n - 0.5) + 0.5, 0, 1)
        out = _mix(m.color_a, m.color_b, t) * (0.8 + 0.4 * fine)[:, None]
    elif m.kind == ART:
        n = noise(uv[:, 0] * sc + 17.0, uv[:, 1] * sc + 29.0)
        third = 1.0 - m.color_a
        out = np.where(
            (n < 0.42)[:, None],
            m.color_a[None, :],
            np.where((n < 0.58)[:, None], m.color_b[None, :], third[None, :]),
        )
        out = out * (1 + 0.1 * grain)[:, None]
    else:
        raise ValueError(f"unknown texture kind {m.kind}; expected one of {KIND_NAMES}")
    return np.clip(out, 0.0, 1.0).astype(np.float32)

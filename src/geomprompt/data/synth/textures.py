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


@lru_cache(maxsize=1)
def _padded_bank() -> np.ndarray:
    """The bank with one wrapped row and column appended, flattened ``((B+1)**2,)``."""
    return np.pad(noise_bank(), ((0, 1), (0, 1)), mode="wrap").ravel()


def noise(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear value noise at continuous coordinates (about one feature per unit), in [0, 1]."""
    bank = _padded_bank()
    x = (x * _CELL).astype(np.float32)
    y = (y * _CELL).astype(np.float32)
    x0 = np.floor(x)
    y0 = np.floor(y)
    fx = x - x0
    fy = y - y0
    m = _BANK - 1
    idx = (y0.astype(np.int64) & m) * (_BANK + 1) + (x0.astype(np.int64) & m)
    a, b = bank[idx], bank[idx + 1]
    c, d = bank[idx + _BANK + 1], bank[idx + _BANK + 2]
    top = a + (b - a) * fx
    bot = c + (d - c) * fx
    return top + (bot - top) * fy


def hash01(i: np.ndarray, j: np.ndarray, salt: int) -> np.ndarray:
    """Deterministic integer hash of lattice cells to [0, 1) (wrapping int64 arithmetic)."""
    with np.errstate(over="ignore"):
        h = i.astype(np.int64) * 374761393 + j.astype(np.int64) * 668265263 + salt * 362437
        h = (h ^ (h >> 13)) * 1274126177
        h = h ^ (h >> 16)
    return (h & 0xFFFF).astype(np.float32) * np.float32(1 / 65536)


_F = np.float32


def _frac(x: np.ndarray) -> np.ndarray:
    return x - np.floor(x)  # much faster than ``x % 1.0``


def _rotate(u: np.ndarray, v: np.ndarray, angle: float) -> tuple[np.ndarray, np.ndarray]:
    c, s = _F(np.cos(angle)), _F(np.sin(angle))
    return u * c + v * s, v * c - u * s


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Planar blend ``(3,), (3,), (P,) -> (3, P)``."""
    return np.stack([a[c] + (b[c] - a[c]) * t for c in range(3)])


def _scale(a: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Planar ``(3,) * (P,) -> (3, P)``."""
    return np.stack([a[c] * g for c in range(3)])


def albedo(material: Material, uv: np.ndarray, salt: int = 0) -> np.ndarray:
    """Linear RGB albedo of ``material`` at surface coordinates, planar:
    ``uv (P, 2) -> (3, P)`` in [0, 1].

    Args:
        material: the material (kind, colours, frequency, orientation, contrast, offset).
        uv: surface coordinates in metres.
        salt: extra hash salt (e.g. the material id) so that planks and tiles differ.
    """
    m = material
    off = m.offset.astype(_F)
    u = uv[:, 0].astype(_F) + off[0]
    v = uv[:, 1].astype(_F) + off[1]
    a, b = m.color_a.astype(_F), m.color_b.astype(_F)
    sc, contrast = _F(m.scale), _F(m.contrast)
    if m.kind == PLAIN:
        n = noise(u * sc, v * sc) - _F(0.5)
        g = noise(u * _F(23.0) + _F(11.0), v * _F(23.0) + _F(5.0)) - _F(0.5)
        out = _scale(a, 1 + 2 * contrast * n + _F(0.15) * g)
    elif m.kind == STRIPES:
        s, q = _rotate(u, v, m.angle)
        phase = s * sc + _F(0.3) * noise(q * _F(2.0), s * _F(0.5))
        stripe = np.clip((np.abs(_frac(phase) - _F(0.5)) - _F(0.22)) * _F(12) + _F(0.5), 0, 1)
        g = noise(u * _F(23.0) + _F(11.0), v * _F(23.0) + _F(5.0)) - _F(0.5)
        out = _mix(a, b, stripe) * (1 + _F(0.2) * g)
    elif m.kind == WOOD:
        s, q = _rotate(u, v, m.angle)
        ss = s * sc
        plank = np.floor(ss)
        stagger = np.floor(q * sc * _F(0.25) + hash01(plank, plank, 7) * _F(4))
        jit = _F(0.8) + _F(0.4) * hash01(plank, stagger, salt)
        warp = noise(s * _F(6.0), q * _F(0.6)) * _F(3.0)
        rings = _F(0.5) + _F(0.5) * np.sin(_F(2 * np.pi) * (ss * _F(6.0) + warp))
        seam = np.clip(np.abs(ss - plank - _F(0.5)) * 2 - _F(0.9), 0, 1) * _F(6)  # joints
        t = rings * contrast * 2 + _F(0.4) * (noise(s * _F(30), q * _F(2)) - _F(0.5)) + seam
        out = _mix(a, b, np.clip(t, 0, 1)) * jit
    elif m.kind == TILES:
        cu, cv = u * sc, v * sc
        iu, iv = np.floor(cu), np.floor(cv)
        fu, fv = cu - iu, cv - iv
        edge = np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv))
        grout = np.clip((_F(0.05) - edge) * _F(40), 0, 1)
        g = noise(u * _F(23.0) + _F(11.0), v * _F(23.0) + _F(5.0)) - _F(0.5)
        jit = 1 + contrast * (hash01(iu, iv, salt) - _F(0.5)) * 2 + _F(0.1) * g
        if m.contrast > 0.2:  # checker: every other tile darker
            jit = jit * np.where((iu + iv) % 2 == 0, _F(0.8), _F(1.0))
        out = _mix(a, b, grout) * (jit + (1 - jit) * grout)
    elif m.kind == FABRIC:
        n = noise(u * sc, v * sc)
        fine = noise(u * _F(41.0) + _F(3.0), v * _F(41.0) + _F(9.0))
        t = np.clip(contrast * 2 * (n - _F(0.5)) + _F(0.5), 0, 1)
        out = _mix(a, b, t) * (_F(0.8) + _F(0.4) * fine)
    elif m.kind == ART:
        n = noise(u * sc + _F(17.0), v * sc + _F(29.0))
        third = 1 - a
        out = np.stack(
            [np.where(n < 0.42, a[c], np.where(n < 0.58, b[c], third[c])) for c in range(3)]
        )
    else:
        raise ValueError(f"unknown texture kind {m.kind}; expected one of {KIND_NAMES}")
    return np.clip(out, 0, 1).astype(_F, copy=False)

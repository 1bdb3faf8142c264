"""Material families for the synthetic rooms.

Several classes draw from the same families on purpose (walls, ceilings, cabinets and shelves
share "paint"; floors, tables, cabinets, chairs and nightstands share "wood"; beds, sofas and
chairs share "fabric"), and the layout often copies one object's material onto another (a
cabinet in the wall's own paint, a table in the floor's wood), so colour and texture alone do
not tell these classes apart: geometry does.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

import colorsys

import numpy as np

from geomprompt.data.synth import textures as tx
from geomprompt.data.synth.scene import Material


def _hsv(rng: np.random.Generator, h: tuple, s: tuple, v: tuple) -> np.ndarray:
    """A colour drawn in HSV ranges, returned as linear RGB (sRGB gamma removed)."""
    hue = rng.uniform(*h) % 1.0
    rgb = colorsys.hsv_to_rgb(hue, rng.uniform(*s), rng.uniform(*v))
    return np.asarray(rgb, np.float32) ** 2.2


def _offset(rng: np.random.Generator) -> np.ndarray:
    return rng.uniform(0, 64, 2).astype(np.float32)


def paint(rng: np.random.Generator) -> Material:
    """Painted plaster or wallpaper: pale, low saturation; plain (70%) or striped."""
    a = _hsv(rng, (0, 1), (0.0, 0.35), (0.55, 0.97))
    if rng.random() < 0.7:
        return Material(
            tx.PLAIN, a, a, rng.uniform(0.5, 3), 0.0, rng.uniform(0.05, 0.2), _offset(rng)
        )
    b = np.clip(a * rng.uniform(0.55, 0.85), 0, 1)
    angle = 0.0 if rng.random() < 0.8 else np.pi / 2  # vertical stripes mostly
    return Material(tx.STRIPES, a, b, rng.uniform(3, 9), angle, 0.2, _offset(rng))


def wood(rng: np.random.Generator) -> Material:
    """Wood: brown to blond hues, planks with grain."""
    light = _hsv(rng, (0.04, 0.12), (0.25, 0.7), (0.35, 0.9))
    dark = np.clip(light * rng.uniform(0.45, 0.75), 0, 1)
    return Material(
        tx.WOOD,
        light,
        dark,
        rng.uniform(3, 9),
        rng.choice([0.0, np.pi / 2]) + rng.uniform(-0.05, 0.05),
        rng.uniform(0.15, 0.45),
        _offset(rng),
    )


def tiles(rng: np.random.Generator) -> Material:
    """Ceramic tiles with grout lines, sometimes a checker pattern."""
    a = _hsv(rng, (0, 1), (0.0, 0.4), (0.4, 0.95))
    grout = _hsv(rng, (0, 1), (0.0, 0.1), (0.3, 0.8))
    return Material(
        tx.TILES, a, grout, rng.uniform(1.5, 4.5), 0.0, rng.uniform(0.03, 0.35), _offset(rng)
    )


def fabric(rng: np.random.Generator) -> Material:
    """Upholstery or carpet: any hue, soft mottling between two nearby colours."""
    a = _hsv(rng, (0, 1), (0.1, 0.75), (0.2, 0.9))
    b = np.clip(a * rng.uniform(0.6, 1.3, 3), 0, 1).astype(np.float32)
    return Material(tx.FABRIC, a, b, rng.uniform(2, 8), 0.0, rng.uniform(0.2, 0.6), _offset(rng))


def art(rng: np.random.Generator) -> Material:
    """Framed pictures: saturated, high-contrast blobs."""
    a = _hsv(rng, (0, 1), (0.4, 1.0), (0.3, 1.0))
    b = _hsv(rng, (0, 1), (0.3, 1.0), (0.2, 1.0))
    return Material(tx.ART, a, b, rng.uniform(3, 9), 0.0, 0.5, _offset(rng))


def books(rng: np.random.Generator) -> Material:
    """A row of book spines: narrow vertical stripes of two colours."""
    a = _hsv(rng, (0, 1), (0.3, 0.9), (0.2, 0.9))
    b = _hsv(rng, (0, 1), (0.3, 0.9), (0.2, 0.9))
    return Material(tx.STRIPES, a, b, rng.uniform(18, 35), 0.0, 0.2, _offset(rng))


def metal(rng: np.random.Generator) -> Material:
    """Legs, handles and lamp poles: grey or black, plain."""
    a = _hsv(rng, (0, 1), (0.0, 0.1), (0.1, 0.8))
    return Material(tx.PLAIN, a, a, 2.0, 0.0, 0.05, _offset(rng), finish="shiny")


def lampshade(rng: np.random.Generator) -> Material:
    """A glowing lamp shade: warm white, emissive."""
    a = _hsv(rng, (0.08, 0.16), (0.05, 0.35), (0.75, 1.0))
    return Material(tx.FABRIC, a, a * 0.9, 4.0, 0.0, 0.2, _offset(rng), emissive=True)


def sky(rng: np.random.Generator) -> Material:
    """Window glass seen against daylight: bright, bluish, emissive."""
    a = _hsv(rng, (0.5, 0.62), (0.05, 0.35), (0.8, 1.0))
    return Material(tx.PLAIN, a, a, 1.0, 0.0, 0.04, _offset(rng), emissive=True, finish="glass")


def any_material(rng: np.random.Generator) -> Material:
    """A material of a random family (clutter objects)."""
    return (paint, wood, tiles, fabric, art, metal)[int(rng.integers(6))](rng)

"""Furniture made of boxes and vertical cylinders, in an object-local frame.

Local frame: ``x`` across the object, ``y`` up from its base, ``z`` front (-) to back (+), so
an object placed against a wall has its back at ``z = +half_z``. Each part names a material
*role* ("body", "legs", "fabric", ...) that the layout maps to a scene material.

Sizes are realistic (metres) and overlap between classes of the same family only where real
furniture does (a nightstand is a short cabinet; a bed is a wide, long, low sofa without arms).

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from geomprompt.data.synth.scene import LABEL, Footprint, SceneBuilder, yaw_matrix


@dataclass
class Part:
    """One primitive: a box (``half`` = half sizes) or a cylinder (``half = (r, h/2, r)``)."""

    cyl: bool
    center: tuple[float, float, float]
    half: tuple[float, float, float]
    label: int
    role: str


@dataclass
class Furniture:
    """A piece of furniture: its parts, floor footprint half-size and height."""

    name: str
    half_x: float
    half_z: float
    height: float
    parts: list[Part] = field(default_factory=list)

    def box(self, center, half, role: str, label: int | None = None) -> None:
        self.parts.append(Part(False, tuple(center), tuple(half), _lab(self, label), role))

    def cyl(self, x: float, z: float, r: float, y0: float, y1: float, role: str, label=None):
        c = (x, (y0 + y1) / 2, z)
        self.parts.append(Part(True, c, (r, (y1 - y0) / 2, r), _lab(self, label), role))


def _lab(f: Furniture, label: int | None) -> int:
    return LABEL.get(f.name, 0) if label is None else label


def u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def bed(rng: np.random.Generator) -> Furniture:
    w, length = u(rng, 0.9, 1.7), u(rng, 1.9, 2.15)
    fh, mh, hb = u(rng, 0.2, 0.35), u(rng, 0.14, 0.25), u(rng, 0.75, 1.2)
    f = Furniture("bed", w / 2, length / 2, hb)
    f.box((0, fh / 2, 0), (w / 2, fh / 2, length / 2), "body")
    f.box((0, fh + mh / 2, -0.02), (w / 2 - 0.03, mh / 2, length / 2 - 0.06), "fabric")
    f.box((0, hb / 2, length / 2 - 0.03), (w / 2 + 0.02, hb / 2, 0.03), "body")
    top = fh + mh
    n_pillows = 1 if w < 1.2 else 2
    pw = (w - 0.2) / n_pillows / 2
    for k in range(n_pillows):
        x = -w / 2 + 0.1 + pw * (2 * k + 1)
        f.box((x, top + 0.05, length / 2 - 0.3), (pw - 0.03, 0.05, 0.18), "fabric2")
    return f


def cabinet(rng: np.random.Generator) -> Furniture:
    w, d, h = u(rng, 0.5, 1.8), u(rng, 0.35, 0.6), u(rng, 0.75, 2.1)
    f = Furniture("cabinet", w / 2, d / 2, h)
    f.box((0, h / 2, 0), (w / 2, h / 2, d / 2), "body")
    doors = 1 if w < 0.8 else 2
    for k in range(doors):
        x = 0.0 if doors == 1 else (-0.06 if k == 0 else 0.06)
        f.box((x, h * u(rng, 0.45, 0.6), -d / 2 - 0.012), (0.012, 0.06, 0.012), "metal")
    return f


def nightstand(rng: np.random.Generator) -> Furniture:
    w, d, h = u(rng, 0.38, 0.55), u(rng, 0.33, 0.45), u(rng, 0.42, 0.65)
    f = Furniture("nightstand", w / 2, d / 2, h)
    f.box((0, h / 2, 0), (w / 2, h / 2, d / 2), "body")
    f.box((0, h * 0.7, -d / 2 - 0.01), (0.05, 0.012, 0.01), "metal")
    return f


def table(rng: np.random.Generator) -> Furniture:
    h, t = u(rng, 0.68, 0.78), u(rng, 0.03, 0.06)
    if rng.random() < 0.3:  # round pedestal table
        r = u(rng, 0.4, 0.6)
        f = Furniture("table", r, r, h)
        f.cyl(0, 0, r, h - t, h, "body")
        f.cyl(0, 0, u(rng, 0.03, 0.06), 0.02, h - t, "legs")
        f.cyl(0, 0, u(rng, 0.2, 0.3), 0.0, 0.03, "legs")
        return f
    w, d = u(rng, 0.8, 1.8), u(rng, 0.6, 1.0)
    f = Furniture("table", w / 2, d / 2, h)
    f.box((0, h - t / 2, 0), (w / 2, t / 2, d / 2), "body")
    leg = u(rng, 0.02, 0.04)
    for sx in (-1, 1):
        for sz in (-1, 1):
            c = (sx * (w / 2 - leg - 0.03), (h - t) / 2, sz * (d / 2 - leg - 0.03))
            f.box(c, (leg, (h - t) / 2, leg), "legs")
    return f


def chair(rng: np.random.Generator) -> Furniture:
    s, sh, st = u(rng, 0.4, 0.5), u(rng, 0.42, 0.48), u(rng, 0.04, 0.07)
    bh = u(rng, 0.35, 0.5)
    f = Furniture("chair", s / 2, s / 2, sh + bh)
    f.box((0, sh - st / 2, 0), (s / 2, st / 2, s / 2), "seat")
    leg = 0.018
    for sx in (-1, 1):
        for sz in (-1, 1):
            c = (sx * (s / 2 - leg - 0.01), (sh - st) / 2, sz * (s / 2 - leg - 0.01))
            f.box(c, (leg, (sh - st) / 2, leg), "legs")
    f.box((0, sh + bh / 2, s / 2 - 0.02), (s / 2, bh / 2, 0.02), "seat")
    return f


def sofa(rng: np.random.Generator) -> Furniture:
    w, d = u(rng, 1.4, 2.4), u(rng, 0.8, 0.95)
    sh, bh, ah, aw = u(rng, 0.38, 0.46), u(rng, 0.75, 0.95), u(rng, 0.55, 0.68), u(rng, 0.1, 0.2)
    bd = u(rng, 0.15, 0.25)
    f = Furniture("sofa", w / 2, d / 2, bh)
    f.box((0, sh / 2, -bd / 2), (w / 2 - aw, sh / 2, d / 2 - bd / 2), "fabric")
    f.box((0, bh / 2, d / 2 - bd / 2), (w / 2, bh / 2, bd / 2), "fabric")
    for sx in (-1, 1):
        f.box((sx * (w / 2 - aw / 2), ah / 2, 0), (aw / 2, ah / 2, d / 2), "fabric")
    n_cushions = int(rng.integers(0, 3))
    for k in range(n_cushions):
        x = (k - (n_cushions - 1) / 2) * 0.5
        f.box((x, sh + 0.2, d / 2 - bd - 0.08), (0.2, 0.18, 0.07), "fabric2")
    return f


def shelf(rng: np.random.Generator) -> Furniture:
    w, d, h, t = u(rng, 0.6, 1.2), u(rng, 0.28, 0.4), u(rng, 0.9, 2.0), u(rng, 0.02, 0.035)
    f = Furniture("shelf", w / 2, d / 2, h)
    for sx in (-1, 1):
        f.box((sx * (w / 2 - t / 2), h / 2, 0), (t / 2, h / 2, d / 2), "body")
    f.box((0, h / 2, d / 2 - 0.005), (w / 2 - t, h / 2, 0.005), "body")
    n = max(2, int(round(h / u(rng, 0.3, 0.42))))
    gap = (h - t) / n
    for k in range(n + 1):
        f.box((0, t / 2 + k * gap, 0), (w / 2 - t, t / 2, d / 2), "body")
    for k in range(n):
        if rng.random() < 0.75:
            bw = u(rng, 0.3, 0.9) * (w / 2 - t)
            x = u(rng, -(w / 2 - t - bw), w / 2 - t - bw)
            bh = min(gap - t - 0.02, u(rng, 0.15, 0.3))
            y = t + k * gap + bh / 2
            f.box((x, y, 0.02), (bw, bh / 2, d / 2 - 0.04), f"books{k % 3}")
    return f


def picture(rng: np.random.Generator) -> Furniture:
    w, h = u(rng, 0.3, 1.0), u(rng, 0.25, 0.8)
    f = Furniture("picture", w / 2, 0.015, h)
    f.box((0, h / 2, 0), (w / 2, h / 2, 0.015), "art")
    return f


def window(rng: np.random.Generator) -> Furniture:
    """A window (unlabelled, like SUN RGB-D classes outside the list): frame, glass, mullion."""
    w, h = u(rng, 0.7, 1.6), u(rng, 0.8, 1.4)
    f = Furniture("window", w / 2 + 0.05, 0.03, h + 0.1)
    f.box((0, h / 2 + 0.05, 0.01), (w / 2 + 0.05, h / 2 + 0.05, 0.02), "frame")
    f.box((0, h / 2 + 0.05, 0.005), (w / 2, h / 2, 0.02), "glass")
    f.box((0, h / 2 + 0.05, 0.0), (0.02, h / 2, 0.03), "frame")
    return f


def door(rng: np.random.Generator) -> Furniture:
    """A door in a wall (unlabelled): leaf, frame and handle."""
    w, h = u(rng, 0.8, 0.95), u(rng, 1.95, 2.1)
    f = Furniture("door", w / 2 + 0.06, 0.03, h + 0.04)
    f.box((0, (h + 0.04) / 2, 0.01), (w / 2 + 0.06, (h + 0.04) / 2, 0.02), "frame")
    f.box((0, h / 2, 0.0), (w / 2, h / 2, 0.025), "body")
    f.box((w / 2 - 0.08, 1.0, -0.04), (0.05, 0.012, 0.015), "metal")
    return f


def lamp(rng: np.random.Generator, table_top: bool = False) -> Furniture:
    if table_top:
        pole, sr, shh = u(rng, 0.2, 0.35), u(rng, 0.1, 0.15), u(rng, 0.14, 0.2)
    else:
        pole, sr, shh = u(rng, 1.2, 1.6), u(rng, 0.15, 0.25), u(rng, 0.22, 0.35)
    f = Furniture("lamp", sr, sr, pole + shh)
    f.cyl(0, 0, sr * 0.6, 0.0, 0.03, "metal")
    f.cyl(0, 0, u(rng, 0.012, 0.025), 0.03, pole, "metal")
    f.cyl(0, 0, sr, pole, pole + shh, "shade")
    return f


def clutter(rng: np.random.Generator) -> Furniture:
    """Unlabelled odds and ends (label 0): a box or a drum."""
    s = u(rng, 0.12, 0.45)
    h = u(rng, 0.1, 0.5)
    f = Furniture("clutter", s / 2, s / 2, h)
    if rng.random() < 0.5:
        f.box((0, h / 2, 0), (s / 2, h / 2, u(rng, 0.4, 1.0) * s / 2), "body", label=0)
    else:
        f.cyl(0, 0, s / 2, 0, h, "body", label=0)
    return f


def add_furniture(
    builder: SceneBuilder,
    furn: Furniture,
    x: float,
    z: float,
    yaw: float,
    materials: dict[str, int],
    y_base: float = 0.0,
    footprint: bool = True,
) -> int:
    """Instantiate ``furn`` at floor position (x, z), base height ``y_base``, rotated by ``yaw``.

    Args:
        materials: material id for every role the parts use.
        footprint: record a floor footprint for contact shadows.

    Returns:
        The new object id.
    """
    obj = builder.new_object()
    rot = yaw_matrix(yaw)
    base = np.array([x, y_base, z])
    for p in furn.parts:
        c = base + rot @ np.asarray(p.center)
        mat = materials[p.role]
        if p.cyl:
            builder.cylinder(
                c[[0, 2]], p.half[0], c[1] - p.half[1], c[1] + p.half[1], p.label, mat, obj
            )
        else:
            builder.box(c, p.half, yaw, p.label, mat, obj)
    if footprint:
        builder.footprints.append(
            Footprint(
                np.array([x, z]),
                np.array([furn.half_x, furn.half_z]),
                yaw,
                y_base + furn.height,
                obj,
            )
        )
    return obj

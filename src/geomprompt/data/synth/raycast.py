"""Vectorised analytic ray casting for the synthetic rooms: room planes, boxes, cylinders.

The room is hit by every ray (the camera is inside it). Each box or cylinder is only tested on
the pixels of its projected screen rectangle: all (pixel, primitive) pairs are packed into flat
arrays, intersected in one vectorised pass, and resolved against the room by a z-buffer
(``np.minimum.at``). Ray directions are unnormalised with unit camera-z component, so the ray
parameter of a hit is the camera-z depth.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from geomprompt.data.synth.scene import Camera, Scene

_EPS_T = 1e-3  # hits closer than this (1 mm) are ignored
_NEAR = 0.05  # a primitive with a corner this close to the camera plane gets the full screen


@dataclass
class Hits:
    """Per-pixel result of :func:`raycast` for an image of ``N = H*W`` pixels.

    Attributes:
        depth: camera-z depth in metres ``(N,)``.
        surf: surface id ``(N,)`` (see :mod:`.scene`).
        normal: world-space unit normal ``(N, 3)``.
        uv: surface coordinates in metres ``(N, 2)`` (for textures).
        point: world-space hit point ``(N, 3)``.
    """

    depth: np.ndarray
    surf: np.ndarray
    normal: np.ndarray
    uv: np.ndarray
    point: np.ndarray


def _safe(d: np.ndarray) -> np.ndarray:
    return np.where(np.abs(d) < 1e-9, np.float32(1e-9), d)


def intersect_room(
    origin: np.ndarray, dirs: tuple[np.ndarray, ...], room: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exit point of every ray from inside the axis-aligned room box.

    Args:
        origin: camera position ``(3,)``, inside the room.
        dirs: ray direction components ``(dx, dy, dz)``, each ``(N,)``.
        room: room size ``(3,)``.

    Returns:
        t ``(N,)``, surface id ``(N,)`` (0..5), normal ``(N, 3)``, uv ``(N, 2)``.
    """
    f32 = np.float32
    ts = []
    for a in range(3):
        d = _safe(dirs[a])
        ts.append((np.where(d > 0, f32(room[a]), f32(0)) - f32(origin[a])) / d)
    t = np.minimum(np.minimum(ts[0], ts[1]), ts[2])
    axis = np.where(ts[0] == t, 0, np.where(ts[1] == t, 1, 2))
    d_axis = np.where(axis == 0, dirs[0], np.where(axis == 1, dirs[1], dirs[2]))
    positive = (d_axis > 0).astype(np.int64)
    # axis y: floor (0) going down, ceiling (1) up; axis x: walls 2/3; axis z: walls 4/5
    surf = np.where(axis == 1, positive, np.where(axis == 0, 2 + positive, 4 + positive))
    sign = np.where(positive == 1, f32(-1), f32(1))
    normal = np.stack([np.where(axis == a, sign, f32(0)) for a in range(3)], axis=1)
    px, py, pz = (f32(origin[a]) + t * dirs[a] for a in range(3))
    # u, v: the two coordinates orthogonal to the normal (the vertical one second on walls)
    u = np.where(axis == 0, pz, px)
    v = np.where(axis == 1, pz, py)
    return t, surf, normal, np.stack([u, v], axis=1)


_EDGES = np.array(
    [(i, i ^ bit) for i in range(8) for bit in (1, 2, 4) if i < i ^ bit], dtype=np.int64
)  # the 12 edges of a box whose 8 corners are indexed by 3 sign bits


def screen_rects(camera: Camera, corners: np.ndarray) -> np.ndarray:
    """Pixel rectangles covering each primitive: ``corners (M, 8, 3) -> (M, 4)`` as
    ``(row0, row1, col0, col1)``, half-open and clipped; empty where off-screen.

    Boxes that cross the camera's near plane are clipped against it first (the points where
    their edges cross the plane join the corners in front), so a box reaching behind the camera
    covers only the part of the screen it can reach.
    """
    m = corners.shape[0]
    rects = np.zeros((m, 4), np.int64)
    if m == 0:
        return rects
    z = (corners - camera.position) @ camera.forward  # (M, 8)
    zi, zj = z[:, _EDGES[:, 0]], z[:, _EDGES[:, 1]]  # (M, 12)
    cross = (zi - _NEAR) * (zj - _NEAR) < 0
    frac = np.where(cross, (_NEAR - zi) / np.where(cross, zj - zi, 1.0), 0.0)
    pi, pj = corners[:, _EDGES[:, 0]], corners[:, _EDGES[:, 1]]
    cut = pi + frac[..., None] * (pj - pi)  # (M, 12, 3), on the near plane where ``cross``
    pts = np.concatenate([corners, cut], axis=1)
    valid = np.concatenate([z >= _NEAR, cross], axis=1)
    col, row, _ = camera.project(pts)
    h, w = camera.height, camera.width
    big = 1e9
    r0 = np.where(valid, row, big).min(axis=1)
    r1 = np.where(valid, row, -big).max(axis=1)
    c0 = np.where(valid, col, big).min(axis=1)
    c1 = np.where(valid, col, -big).max(axis=1)
    rects[:, 0] = np.clip(np.floor(r0) - 1, 0, h)
    rects[:, 1] = np.clip(np.ceil(r1) + 2, 0, h)
    rects[:, 2] = np.clip(np.floor(c0) - 1, 0, w)
    rects[:, 3] = np.clip(np.ceil(c1) + 2, 0, w)
    rects[~valid.any(axis=1)] = 0
    return rects


def expand_pairs(rects: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """All (primitive, pixel) pairs inside the rectangles: ``(M, 4) -> prim (P,), pix (P,)``."""
    rh = np.maximum(rects[:, 1] - rects[:, 0], 0)
    rw = np.maximum(rects[:, 3] - rects[:, 2], 0)
    sizes = rh * rw
    total = int(sizes.sum())
    if total == 0:
        return np.zeros(0, np.intp), np.zeros(0, np.intp)
    prim = np.repeat(np.arange(len(rects), dtype=np.int32), sizes)
    starts = (np.cumsum(sizes) - sizes).astype(np.int32)
    local = np.arange(total, dtype=np.int32) - starts[prim]
    rw_p = rw.astype(np.int32)[prim]
    rows = rects[:, 0].astype(np.int32)[prim] + local // rw_p
    cols = rects[:, 2].astype(np.int32)[prim] + local % rw_p
    return prim, rows * np.int32(width) + cols


def box_corners(center: np.ndarray, half: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World corners of oriented boxes: ``(M,3), (M,3), (M,) -> (M, 8, 3)``."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    local = signs[None] * half[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    wx = c * local[..., 0] + s * local[..., 2]
    wz = -s * local[..., 0] + c * local[..., 2]
    return center[:, None, :] + np.stack([wx, local[..., 1], wz], axis=-1)


def intersect_boxes(scene: Scene, dirs: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Packed slab test of every box on its screen rectangle.

    Args:
        scene: the scene.
        dirs: per-pixel ray direction components ``(dx, dy, dz)``, each ``(N,)`` float32.

    Returns:
        pix, t, surface id, normal ``(P, 3)``, uv ``(P, 2)`` of the pairs that hit.
    """
    cam = scene.camera
    rects = screen_rects(cam, box_corners(scene.box_center, scene.box_half, scene.box_yaw))
    prim, pix = expand_pairs(rects, cam.width)
    if len(prim) == 0:
        return _empty()
    f32 = np.float32
    cos = np.cos(scene.box_yaw).astype(f32)
    sin = np.sin(scene.box_yaw).astype(f32)
    rel = (cam.position[None, :] - scene.box_center).astype(f32)  # (M, 3)
    half = scene.box_half.astype(f32)
    o_loc = (cos * rel[:, 0] - sin * rel[:, 2], rel[:, 1], sin * rel[:, 0] + cos * rel[:, 2])
    # per-primitive slab planes relative to the origin: t = (plane - o) / d
    lo = [(-half[:, a] - o_loc[a]) for a in range(3)]
    hi = [(half[:, a] - o_loc[a]) for a in range(3)]
    dx, dy, dz = dirs[0][pix], dirs[1][pix], dirs[2][pix]
    cp, sp = cos[prim], sin[prim]
    dl = (cp * dx - sp * dz, dy, sp * dx + cp * dz)
    tn, tf = [], []
    for a in range(3):
        inv = 1.0 / _safe(dl[a])
        t1 = lo[a][prim] * inv
        t2 = hi[a][prim] * inv
        tn.append(np.minimum(t1, t2))
        tf.append(np.maximum(t1, t2))
    t_in = np.maximum(np.maximum(tn[0], tn[1]), tn[2])
    t_out = np.minimum(np.minimum(tf[0], tf[1]), tf[2])
    hit = np.flatnonzero((t_in <= t_out) & (t_in > _EPS_T))
    pix, prim, t_in = pix[hit], prim[hit], t_in[hit]
    axis = np.where(tn[0][hit] == t_in, 0, np.where(tn[1][hit] == t_in, 1, 2))
    dl = [c[hit] for c in dl]
    d_axis = np.where(axis == 0, dl[0], np.where(axis == 1, dl[1], dl[2]))
    sign = np.where(d_axis > 0, f32(-1), f32(1))
    nx = np.where(axis == 0, sign, f32(0))
    ny = np.where(axis == 1, sign, f32(0))
    nz = np.where(axis == 2, sign, f32(0))
    cp, sp = cos[prim], sin[prim]
    normal = np.stack([cp * nx + sp * nz, ny, -sp * nx + cp * nz], axis=1)
    # corner-anchored local hit coordinates, for textures
    px, py, pz = (o_loc[a][prim] + t_in * dl[a] + half[prim, a] for a in range(3))
    u = np.where(axis == 0, pz, px)
    v = np.where(axis == 1, pz, py)
    return pix, t_in, prim + 6, normal, np.stack([u, v], axis=1)


def intersect_cylinders(scene: Scene, dirs: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """Packed ray test of vertical cylinders (side and both caps) on their screen rectangles.

    Same arguments and results as :func:`intersect_boxes`.
    """
    cam = scene.camera
    k = len(scene.cyl_radius)
    if k == 0:
        return _empty()
    r = scene.cyl_radius
    center = np.stack(
        [scene.cyl_center[:, 0], scene.cyl_y.mean(axis=1), scene.cyl_center[:, 1]], axis=1
    )
    half = np.stack([r, (scene.cyl_y[:, 1] - scene.cyl_y[:, 0]) / 2, r], axis=1)
    rects = screen_rects(cam, box_corners(center, half, np.zeros(k)))
    prim, pix = expand_pairs(rects, cam.width)
    if len(prim) == 0:
        return _empty()
    o = cam.position.astype(np.float32)
    d = np.stack([c[pix] for c in dirs], axis=1)
    ox = o[0] - scene.cyl_center[prim, 0]
    oz = o[2] - scene.cyl_center[prim, 1]
    rp = r[prim]
    y0, y1 = scene.cyl_y[prim, 0], scene.cyl_y[prim, 1]
    a = d[:, 0] ** 2 + d[:, 2] ** 2
    b = 2 * (ox * d[:, 0] + oz * d[:, 2])
    c = ox**2 + oz**2 - rp**2
    disc = b * b - 4 * a * c
    a_safe = np.maximum(a, 1e-12)
    t_side = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a_safe)
    y_side = o[1] + t_side * d[:, 1]
    ok_side = (disc > 0) & (t_side > _EPS_T) & (y_side >= y0) & (y_side <= y1) & (c > 0)
    t_side = np.where(ok_side, t_side, np.inf)
    dy = _safe(d[:, 1])
    cap_y = np.where(d[:, 1] < 0, y1, y0)
    t_cap = (cap_y - o[1]) / dy
    cx_, cz_ = ox + t_cap * d[:, 0], oz + t_cap * d[:, 2]
    ok_cap = (t_cap > _EPS_T) & (cx_**2 + cz_**2 <= rp**2) & ((o[1] > y1) | (o[1] < y0))
    t_cap = np.where(ok_cap, t_cap, np.inf)
    t = np.minimum(t_side, t_cap)
    hit = np.isfinite(t)
    side = (t_side <= t_cap)[hit]
    pix, prim, t, d = pix[hit], prim[hit], t[hit], d[hit]
    px = (ox[hit] + t * d[:, 0]) / rp[hit]
    pz = (oz[hit] + t * d[:, 2]) / rp[hit]
    py = o[1] + t * d[:, 1]
    up = np.where(d[:, 1] < 0, 1.0, -1.0)
    normal = np.where(
        side[:, None],
        np.stack([px, np.zeros_like(px), pz], axis=1),
        np.stack([np.zeros_like(px), up, np.zeros_like(px)], axis=1),
    ).astype(np.float32)
    angle_u = (np.arctan2(pz, px) + np.pi) * rp[hit]
    uv = np.where(
        side[:, None],
        np.stack([angle_u, py - y0[hit]], axis=1),
        np.stack([px * rp[hit], pz * rp[hit]], axis=1),
    ).astype(np.float32)
    return pix, t.astype(np.float32), prim + 6 + len(scene.box_yaw), normal, uv


def _empty() -> tuple[np.ndarray, ...]:
    z = np.zeros(0, np.float32)
    return (
        np.zeros(0, np.int64),
        z,
        np.zeros(0, np.int64),
        np.zeros((0, 3), np.float32),
        np.zeros((0, 2), np.float32),
    )


def raycast(scene: Scene) -> Hits:
    """Cast one ray per pixel and keep the nearest hit of room, boxes and cylinders."""
    cam = scene.camera
    comps = cam.rays()
    origin = cam.position.astype(np.float32)
    t, surf, normal, uv = intersect_room(origin, comps, scene.room)
    parts = [intersect_boxes(scene, comps), intersect_cylinders(scene, comps)]
    pix = np.concatenate([p[0] for p in parts])
    if len(pix):
        tp = np.concatenate([p[1] for p in parts])
        best = t.copy()
        np.minimum.at(best, pix, tp)
        win = tp <= best[pix]
        wp = pix[win]
        t[wp] = tp[win]
        surf[wp] = np.concatenate([p[2] for p in parts])[win]
        normal[wp] = np.concatenate([p[3] for p in parts])[win]
        uv[wp] = np.concatenate([p[4] for p in parts])[win]
    point = np.stack([origin[a] + t * comps[a] for a in range(3)], axis=1)
    return Hits(depth=t, surf=surf, normal=normal, uv=uv, point=point)

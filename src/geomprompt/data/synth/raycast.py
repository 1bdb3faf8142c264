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
    origin: np.ndarray, dirs: np.ndarray, room: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exit point of every ray from inside the axis-aligned room box.

    Args:
        origin: camera position ``(3,)``, inside the room.
        dirs: ray directions ``(N, 3)``.
        room: room size ``(3,)``.

    Returns:
        t ``(N,)``, surface id ``(N,)`` (0..5), normal ``(N, 3)``, uv ``(N, 2)``.
    """
    d = _safe(dirs)
    bound = np.where(d > 0, room[None, :].astype(np.float32), np.float32(0))
    ts = (bound - origin[None, :].astype(np.float32)) / d  # (N, 3), all > 0
    axis = np.argmin(ts, axis=1)
    t = np.take_along_axis(ts, axis[:, None], axis=1)[:, 0]
    positive = np.take_along_axis(d, axis[:, None], axis=1)[:, 0] > 0
    # axis y: floor (0) when going down, ceiling (1) up; x: walls 2/3; z: walls 4/5
    surf = np.where(axis == 1, positive, np.where(axis == 0, 2 + positive, 4 + positive))
    normal = np.zeros_like(dirs)
    normal[np.arange(len(t)), axis] = np.where(positive, -1.0, 1.0)
    p = origin[None, :] + t[:, None] * dirs
    # u, v: the two coordinates orthogonal to the normal (the vertical one second on walls)
    uv = np.where(
        (axis == 1)[:, None],
        p[:, [0, 2]],
        np.where((axis == 0)[:, None], p[:, [2, 1]], p[:, [0, 1]]),
    )
    return t.astype(np.float32), surf.astype(np.int64), normal, uv.astype(np.float32)


def screen_rects(camera: Camera, corners: np.ndarray) -> np.ndarray:
    """Pixel rectangles covering each primitive: ``corners (M, 8, 3) -> (M, 4)`` as
    ``(row0, row1, col0, col1)``, half-open and clipped; empty where off-screen."""
    m = corners.shape[0]
    rects = np.zeros((m, 4), np.int64)
    if m == 0:
        return rects
    col, row, z = camera.project(corners)
    h, w = camera.height, camera.width
    near = z.min(axis=1) < _NEAR
    rects[:, 0] = np.clip(np.floor(row.min(axis=1)) - 1, 0, h)
    rects[:, 1] = np.clip(np.ceil(row.max(axis=1)) + 2, 0, h)
    rects[:, 2] = np.clip(np.floor(col.min(axis=1)) - 1, 0, w)
    rects[:, 3] = np.clip(np.ceil(col.max(axis=1)) + 2, 0, w)
    rects[near] = (0, h, 0, w)
    behind = z.max(axis=1) <= _NEAR
    rects[behind] = 0
    return rects


def expand_pairs(rects: np.ndarray, width: int) -> tuple[np.ndarray, np.ndarray]:
    """All (primitive, pixel) pairs inside the rectangles: ``(M, 4) -> prim (P,), pix (P,)``."""
    rh = np.maximum(rects[:, 1] - rects[:, 0], 0)
    rw = np.maximum(rects[:, 3] - rects[:, 2], 0)
    sizes = rh * rw
    total = int(sizes.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    prim = np.repeat(np.arange(len(rects)), sizes)
    starts = np.cumsum(sizes) - sizes
    local = np.arange(total) - starts[prim]
    rw_p = rw[prim]
    rows = rects[prim, 0] + local // rw_p
    cols = rects[prim, 2] + local % rw_p
    return prim, rows * width + cols


def box_corners(center: np.ndarray, half: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World corners of oriented boxes: ``(M,3), (M,3), (M,) -> (M, 8, 3)``."""
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    local = signs[None] * half[:, None, :]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    wx = c * local[..., 0] + s * local[..., 2]
    wz = -s * local[..., 0] + c * local[..., 2]
    return center[:, None, :] + np.stack([wx, local[..., 1], wz], axis=-1)


def intersect_boxes(scene: Scene, dirs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Packed slab test of every box on its screen rectangle.

    Returns:
        pix, t, surface id, normal ``(P, 3)``, uv ``(P, 2)`` of the pairs that hit.
    """
    cam = scene.camera
    rects = screen_rects(cam, box_corners(scene.box_center, scene.box_half, scene.box_yaw))
    prim, pix = expand_pairs(rects, cam.width)
    if len(prim) == 0:
        return _empty()
    cos = np.cos(scene.box_yaw).astype(np.float32)
    sin = np.sin(scene.box_yaw).astype(np.float32)
    rel = (cam.position[None, :] - scene.box_center).astype(np.float32)  # (M, 3)
    o_local = np.stack(
        [cos * rel[:, 0] - sin * rel[:, 2], rel[:, 1], sin * rel[:, 0] + cos * rel[:, 2]], axis=1
    )
    d = dirs[pix]
    cp, sp = cos[prim], sin[prim]
    dl = np.stack([cp * d[:, 0] - sp * d[:, 2], d[:, 1], sp * d[:, 0] + cp * d[:, 2]], axis=1)
    ol = o_local[prim]
    hl = scene.box_half[prim]
    inv = 1.0 / _safe(dl)
    t1 = (-hl - ol) * inv
    t2 = (hl - ol) * inv
    tn = np.minimum(t1, t2)
    tf = np.maximum(t1, t2)
    axis = np.argmax(tn, axis=1)
    t_in = np.take_along_axis(tn, axis[:, None], axis=1)[:, 0]
    t_out = tf.min(axis=1)
    hit = (t_in <= t_out) & (t_in > _EPS_T)
    pix, prim, axis, t_in, dl, ol = pix[hit], prim[hit], axis[hit], t_in[hit], dl[hit], ol[hit]
    n = len(pix)
    d_axis = dl[np.arange(n), axis]
    n_local = np.zeros((n, 3), np.float32)
    n_local[np.arange(n), axis] = np.where(d_axis > 0, -1.0, 1.0)
    cp, sp = cos[prim], sin[prim]
    normal = np.stack(
        [cp * n_local[:, 0] + sp * n_local[:, 2], n_local[:, 1], -sp * n_local[:, 0] + cp * n_local[:, 2]],
        axis=1,
    )
    p_local = ol + t_in[:, None] * dl + scene.box_half[prim]  # corner-anchored local coordinates
    uv = np.where(
        (axis == 1)[:, None],
        p_local[:, [0, 2]],
        np.where((axis == 0)[:, None], p_local[:, [2, 1]], p_local[:, [0, 1]]),
    )
    return pix, t_in, prim + 6, normal, uv


def intersect_cylinders(scene: Scene, dirs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Packed ray test of vertical cylinders (side and both caps) on their screen rectangles."""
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
    d = dirs[pix]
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
    dirs = cam.rays()
    origin = cam.position.astype(np.float32)
    t, surf, normal, uv = intersect_room(origin, dirs, scene.room)
    parts = [intersect_boxes(scene, dirs), intersect_cylinders(scene, dirs)]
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
    point = origin[None, :] + t[:, None] * dirs
    return Hits(depth=t, surf=surf, normal=normal, uv=uv, point=point)

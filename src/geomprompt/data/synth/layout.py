"""Random room layouts: room size, materials, camera, lights and furniture placement.

Wall furniture (beds, sofas, cabinets, shelves, nightstands, floor lamps) stands with its back
against the back or a side wall; pictures hang on walls above whatever stands there; a table
with chairs around it and loose clutter stand in the free floor. Placement rejects overlaps of
floor footprints and keeps the camera's own spot free.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

import colorsys

import numpy as np

from geomprompt.data.synth import materials as mt
from geomprompt.data.synth import objects as ob
from geomprompt.data.synth.scene import Camera, Material, Scene, SceneBuilder

_WALLS = ("back", "left", "right")  # the wall behind the camera is never furnished


class _Placer:
    """Floor-footprint bookkeeping: axis-aligned rectangles ``(x0, x1, z0, z1)``."""

    def __init__(self, room: np.ndarray) -> None:
        self.w, self.d = float(room[0]), float(room[2])
        self.rects: list[tuple[float, float, float, float, float]] = []  # + height

    def free(self, x: float, z: float, ex: float, ez: float, margin: float = 0.04) -> bool:
        if x - ex < 0 or x + ex > self.w or z - ez < 0 or z + ez > self.d:
            return False
        for x0, x1, z0, z1, _ in self.rects:
            if (
                x - ex < x1 + margin
                and x + ex > x0 - margin
                and z - ez < z1 + margin
                and z + ez > z0 - margin
            ):
                return False
        return True

    def add(self, x: float, z: float, ex: float, ez: float, height: float) -> None:
        self.rects.append((x - ex, x + ex, z - ez, z + ez, height))

    def height_near(self, x0: float, x1: float, z0: float, z1: float) -> float:
        """Tallest footprint overlapping the given rectangle (0 if none)."""
        h = 0.0
        for a0, a1, b0, b1, hh in self.rects:
            if a0 < x1 and a1 > x0 and b0 < z1 and b1 > z0:
                h = max(h, hh)
        return h


def wall_pose(room: np.ndarray, wall: str, along: float, depth_half: float, gap: float):
    """Floor position and yaw of an object with its back on ``wall``, ``along`` metres along it.

    Returns:
        x, z, yaw, and whether the object's local x runs along world x.
    """
    w, d = float(room[0]), float(room[2])
    if wall == "back":
        return along, d - depth_half - gap, 0.0, True
    if wall == "left":
        return depth_half + gap, along, -np.pi / 2, False
    return w - depth_half - gap, along, np.pi / 2, False


def _wall_length(room: np.ndarray, wall: str) -> float:
    return float(room[0] if wall == "back" else room[2])


def place_on_wall(
    rng: np.random.Generator,
    builder: SceneBuilder,
    placer: _Placer,
    furn: ob.Furniture,
    mats: dict[str, int],
    wall: str | None = None,
    along: float | None = None,
    tries: int = 12,
) -> tuple[str, float] | None:
    """Stand ``furn`` against a wall (random unless given); returns (wall, along) or None."""
    room = builder.room
    for _ in range(tries):
        wl = wall or _WALLS[int(rng.choice(3, p=_wall_weights(room)))]
        length = _wall_length(room, wl)
        lo, hi = furn.half_x + 0.02, length - furn.half_x - 0.02
        if hi <= lo:
            continue
        a = along if along is not None else float(rng.uniform(lo, hi))
        x, z, yaw, aligned = wall_pose(room, wl, a, furn.half_z, float(rng.uniform(0.0, 0.04)))
        ex, ez = (furn.half_x, furn.half_z) if aligned else (furn.half_z, furn.half_x)
        if placer.free(x, z, ex, ez):
            placer.add(x, z, ex, ez, furn.height)
            ob.add_furniture(builder, furn, x, z, yaw, mats)
            return wl, a
        if along is not None:
            return None
    return None


def _wall_weights(room: np.ndarray) -> np.ndarray:
    w = np.array([room[0] * 1.5, room[2], room[2]])
    return w / w.sum()


def hang_on_wall(
    rng: np.random.Generator,
    builder: SceneBuilder,
    placer: _Placer,
    hung: list,
    furn: ob.Furniture,
    mats: dict,
    min_bottom: float = 0.9,
) -> bool:
    """Hang ``furn`` (a picture or window) on a wall above what stands under it, without
    overlapping what already hangs there; returns whether it found a place."""
    room = builder.room
    for _ in range(8):
        wl = _WALLS[int(rng.choice(3, p=_wall_weights(room)))]
        length = _wall_length(room, wl)
        if length < 2 * furn.half_x + 0.2:
            continue
        a = float(rng.uniform(furn.half_x + 0.1, length - furn.half_x - 0.1))
        x, z, yaw, aligned = wall_pose(room, wl, a, furn.half_z, 0.002)
        ex, ez = (furn.half_x, 0.5) if aligned else (0.5, furn.half_x)
        under = placer.height_near(x - ex, x + ex, z - ez, z + ez)
        lo = max(min_bottom, under + 0.1)
        hi = float(room[1]) - furn.height - 0.15
        if hi <= lo:
            continue
        span = (wl, a - furn.half_x, a + furn.half_x)
        if any(h[0] == wl and h[1] < span[2] + 0.1 and h[2] > span[1] - 0.1 for h in hung):
            continue
        hung.append(span)
        y = float(rng.uniform(lo, min(hi, lo + 0.8)))
        ob.add_furniture(builder, furn, x, z, yaw, mats, y_base=y, footprint=False)
        return True
    return False


def place_door(
    rng: np.random.Generator, builder: SceneBuilder, placer: _Placer, hung: list, mats: dict
) -> None:
    """A door on a side or back wall, keeping the floor in front of it free."""
    room = builder.room
    furn = ob.door(rng)
    for _ in range(8):
        wl = _WALLS[int(rng.choice(3, p=_wall_weights(room)))]
        length = _wall_length(room, wl)
        if length < 2 * furn.half_x + 0.3:
            continue
        a = float(rng.uniform(furn.half_x + 0.1, length - furn.half_x - 0.1))
        x, z, yaw, aligned = wall_pose(room, wl, a, 0.35, 0.0)  # the swing area, 0.7 m deep
        ex, ez = (furn.half_x, 0.35) if aligned else (0.35, furn.half_x)
        if not placer.free(x, z, ex, ez):
            continue
        placer.add(x, z, ex, ez, furn.height)
        x, z, yaw, _ = wall_pose(room, wl, a, furn.half_z, 0.001)
        ob.add_furniture(builder, furn, x, z, yaw, mats, footprint=False)
        hung.append((wl, a - furn.half_x, a + furn.half_x))
        return


def make_camera(rng: np.random.Generator, room: np.ndarray, height: int, width: int) -> Camera:
    """A handheld-like pinhole camera near the front wall, looking into the room."""
    w, h, d = room
    pos = np.array(
        [
            rng.uniform(0.3 * w, 0.7 * w),
            rng.uniform(1.0, min(1.7, h - 0.5)),
            rng.uniform(0.25, min(1.2, 0.3 * d)),
        ]
    )
    yaw, pitch, roll = rng.uniform(-0.6, 0.6), rng.uniform(-0.42, 0.06), rng.uniform(-0.04, 0.04)
    fwd = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    right = np.array([np.cos(yaw), 0.0, -np.sin(yaw)])
    up = np.cross(fwd, right)
    right, up = np.cos(roll) * right + np.sin(roll) * up, -np.sin(roll) * right + np.cos(roll) * up
    hfov = np.deg2rad(rng.uniform(55, 70))
    f = width / (2 * np.tan(hfov / 2))
    cx = width / 2 + rng.uniform(-0.02, 0.02) * width
    cy = height / 2 + rng.uniform(-0.02, 0.02) * height
    return Camera(pos, right, up, fwd, float(f), float(f), float(cx), float(cy), height, width)


def _room_materials(rng: np.random.Generator, b: SceneBuilder) -> dict[str, Material]:
    floor = [mt.wood, mt.tiles, mt.fabric][int(rng.choice(3, p=[0.5, 0.3, 0.2]))](rng)
    wall = [mt.paint, mt.tiles, mt.wood][int(rng.choice(3, p=[0.75, 0.1, 0.15]))](rng)
    ceiling = wall.jittered(rng, 0.1) if rng.random() < 0.4 else mt.paint(rng)
    accent = mt.paint(rng) if rng.random() < 0.25 else wall
    return {"floor": floor, "wall": wall, "ceiling": ceiling, "accent": accent}


def sample_scene(rng: np.random.Generator, height: int, width: int) -> Scene:
    """Draw one random furnished room and a camera looking into it."""
    room = np.array([rng.uniform(2.8, 5.5), rng.uniform(2.4, 3.0), rng.uniform(3.2, 6.5)])
    b = SceneBuilder(room)
    cam = make_camera(rng, room, height, width)
    rm = _room_materials(rng, b)
    ids = {k: b.add_material(v) for k, v in rm.items()}
    accent_wall = int(rng.integers(2, 6))
    room_mat = [ids["floor"], ids["ceiling"]] + [ids["wall"]] * 4
    room_mat[accent_wall] = ids["accent"]
    placer = _Placer(room)
    placer.add(cam.position[0], cam.position[2], 0.45, 0.45, 0.0)  # keep the camera spot free
    hung: list = []  # (wall, from, to) spans of things on the walls

    def new(m: Material) -> int:
        return b.add_material(m)

    def like(m: Material, p: float, fallback) -> int:
        return new(m.jittered(rng, 0.12) if rng.random() < p else fallback(rng))

    metal = new(mt.metal(rng))
    upholstery = mt.fabric(rng)
    if rng.random() < 0.4:  # doors and windows are unlabelled (0), as in SUN RGB-D's extra classes
        frame = new(mt.paint(rng) if rng.random() < 0.6 else mt.wood(rng))
        leaf = new(mt.wood(rng) if rng.random() < 0.5 else rm["wall"].jittered(rng, 0.15))
        place_door(rng, b, placer, hung, {"frame": frame, "body": leaf, "metal": metal})
    cab_body: Material | None = None
    # large wall furniture first
    bed_at = None
    if rng.random() < 0.45:
        mats = {"body": like(upholstery, 0.3, mt.wood), "fabric": like(upholstery, 0.5, mt.fabric)}
        mats["fabric2"] = like(b.materials[mats["fabric"]], 0.5, mt.fabric)
        bed = ob.bed(rng)
        bed_at = place_on_wall(rng, b, placer, bed, mats)
    if rng.random() < 0.5:
        sofa_mats = {"fabric": new(upholstery.jittered(rng)), "fabric2": new(mt.fabric(rng))}
        place_on_wall(rng, b, placer, ob.sofa(rng), sofa_mats)
    for _ in range(int(rng.choice([0, 1, 1, 2, 2, 3]))):
        pick = rng.random()
        cab_body = (
            rm["wall"].jittered(rng, 0.1)
            if pick < 0.45
            else (mt.wood(rng) if pick < 0.8 else mt.paint(rng))
        )
        place_on_wall(rng, b, placer, ob.cabinet(rng), {"body": new(cab_body), "metal": metal})
    for _ in range(int(rng.choice([0, 1, 1, 2]))):
        body = (
            rm["wall"].jittered(rng, 0.1)
            if rng.random() < 0.3
            else (mt.wood(rng) if rng.random() < 0.7 else mt.paint(rng))
        )
        mats = {"body": new(body)} | {f"books{k}": new(mt.books(rng)) for k in range(3)}
        place_on_wall(rng, b, placer, ob.shelf(rng), mats)
    # nightstands, next to the bed when there is one
    n_ns = (
        int(rng.choice([1, 2]))
        if bed_at is not None and rng.random() < 0.85
        else int(rng.random() < 0.3)
    )
    for k in range(n_ns):
        src = (
            cab_body
            if cab_body is not None and rng.random() < 0.6
            else (rm["wall"] if rng.random() < 0.3 else mt.wood(rng))
        )
        mats = {"body": new(src.jittered(rng, 0.1)), "metal": metal}
        ns = ob.nightstand(rng)
        spot = None
        if bed_at is not None:
            side = 1 if k == 0 else -1
            along = bed_at[1] + side * (bed.half_x + ns.half_x + rng.uniform(0.03, 0.15))
            spot = place_on_wall(rng, b, placer, ns, mats, wall=bed_at[0], along=along)
        if spot is None:
            spot = place_on_wall(rng, b, placer, ns, mats)
        if spot is not None and rng.random() < 0.45:
            fp = b.footprints[-1]
            shade = new(mt.lampshade(rng))
            lamp = ob.lamp(rng, table_top=True)
            ob.add_furniture(
                b,
                lamp,
                fp.center[0],
                fp.center[1],
                0.0,
                {"metal": metal, "shade": shade},
                y_base=fp.height,
                footprint=False,
            )
    # table and chairs in the free floor
    if rng.random() < 0.65:
        _table_group(rng, b, placer, rm, new, metal, cam)
    elif rng.random() < 0.3:
        ch = ob.chair(rng)
        mats = {"seat": new(mt.fabric(rng) if rng.random() < 0.5 else mt.wood(rng)), "legs": metal}
        _free_spot(rng, b, placer, ch, mats, cam)
    if rng.random() < 0.5:
        shade = new(mt.lampshade(rng) if rng.random() < 0.7 else mt.fabric(rng))
        place_on_wall(rng, b, placer, ob.lamp(rng), {"metal": metal, "shade": shade})
    if rng.random() < 0.45:
        frame = new(mt.paint(rng) if rng.random() < 0.7 else mt.wood(rng))
        mats = {"frame": frame, "glass": new(mt.sky(rng))}
        hang_on_wall(rng, b, placer, hung, ob.window(rng), mats, min_bottom=0.75)
    for _ in range(int(rng.choice([0, 1, 1, 2, 3]))):
        hang_on_wall(rng, b, placer, hung, ob.picture(rng), {"art": new(mt.art(rng))})
    for _ in range(int(rng.integers(0, 4))):
        _free_spot(rng, b, placer, ob.clutter(rng), {"body": new(mt.any_material(rng))}, cam)
    return b.build(cam, np.array(room_mat), _lights(rng, room))


def _free_spot(rng, b, placer, furn, mats, cam, region=None) -> tuple[float, float] | None:
    room = b.room
    for _ in range(15):
        if region is None:
            x = rng.uniform(furn.half_x + 0.1, room[0] - furn.half_x - 0.1)
            z = rng.uniform(cam.position[2] + 0.6, room[2] - furn.half_z - 0.1)
        else:
            x, z = region(rng)
        yaw = float(rng.uniform(-np.pi, np.pi))
        e = float(np.hypot(furn.half_x, furn.half_z))
        if placer.free(x, z, e, e):
            placer.add(x, z, e, e, furn.height)
            ob.add_furniture(b, furn, x, z, yaw, mats)
            return x, z
    return None


def _table_group(rng, b, placer, rm, new, metal, cam) -> None:
    """A table (often in the floor's own material) with chairs facing it."""
    floor_like = rng.random() < 0.45
    body = new(rm["floor"].jittered(rng, 0.1) if floor_like else mt.wood(rng))
    legs = body if rng.random() < 0.5 else metal
    tb = ob.table(rng)
    room = b.room
    for _ in range(15):
        x = (
            rng.uniform(tb.half_x + 0.7, room[0] - tb.half_x - 0.7)
            if room[0] > 2 * tb.half_x + 1.4
            else room[0] / 2
        )
        z = rng.uniform(
            cam.position[2] + 1.3, max(cam.position[2] + 1.4, room[2] - tb.half_z - 0.7)
        )
        yaw = float(rng.choice([0.0, np.pi / 2]) + rng.uniform(-0.2, 0.2))
        ex = abs(np.cos(yaw)) * tb.half_x + abs(np.sin(yaw)) * tb.half_z
        ez = abs(np.sin(yaw)) * tb.half_x + abs(np.cos(yaw)) * tb.half_z
        if placer.free(x, z, ex, ez):
            break
    else:
        return
    ob.add_furniture(b, tb, x, z, yaw, {"body": body, "legs": legs})
    seat = (
        body if rng.random() < 0.4 else new(mt.fabric(rng) if rng.random() < 0.5 else mt.wood(rng))
    )
    chair_legs = metal if rng.random() < 0.6 else seat
    n = int(rng.integers(1, 5))
    sides = rng.permutation(4)[:n]
    c, s = np.cos(yaw), np.sin(yaw)
    for side in sides:
        ch = ob.chair(rng)
        # side 0/1: along table-local z (front/back), 2/3: along local x (ends)
        sign = 1 if side % 2 else -1
        if side < 2:
            lx, lz = (
                rng.uniform(-0.4, 0.4) * tb.half_x,
                sign * (tb.half_z + ch.half_z + rng.uniform(0.0, 0.3)),
            )
        else:
            lx, lz = (
                sign * (tb.half_x + ch.half_z + rng.uniform(0.0, 0.3)),
                rng.uniform(-0.3, 0.3) * tb.half_z,
            )
        px, pz = x + c * lx + s * lz, z - s * lx + c * lz
        vx, vz = x - px, z - pz
        cyaw = float(np.arctan2(-vx, -vz) + rng.uniform(-0.3, 0.3))
        e = float(np.hypot(ch.half_x, ch.half_z)) * 0.8
        if placer.free(px, pz, e, e, margin=0.0):
            placer.add(px, pz, e, e, ch.height)
            ob.add_furniture(b, ch, px, pz, cyaw, {"seat": seat, "legs": chair_legs})
    placer.add(x, z, ex, ez, tb.height)  # after the chairs, which may tuck under its edge


def _lights(rng: np.random.Generator, room: np.ndarray) -> dict:
    w, h, d = room
    light = np.array(
        [rng.uniform(0.2 * w, 0.8 * w), h - rng.uniform(0.15, 0.5), rng.uniform(0.3 * d, 0.9 * d)]
    )
    tint = np.array(colorsys.hsv_to_rgb(rng.uniform(0.05, 0.6), rng.uniform(0.0, 0.25), 1.0))
    fill = rng.normal(size=3)
    fill[1] = abs(fill[1]) * 0.5 + 0.2
    fill /= np.linalg.norm(fill)
    return {
        "light_pos": light,
        "light_color": (tint / tint.max()).astype(np.float32),
        "light_power": float(rng.uniform(0.8, 1.6)),
        "fill_dir": fill.astype(np.float32),
        "fill_power": float(rng.uniform(0.1, 0.4)),
        "ambient": float(rng.uniform(0.15, 0.35)),
    }

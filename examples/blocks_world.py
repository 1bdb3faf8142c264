"""A second, independent RGB-D scene generator: a "blocks world" in the SUN RGB-D folder layout.

It shares no code with ``geomprompt.data.synth`` (it uses only numpy and OpenCV) and makes a
different kind of scene: boxes, pillars and balls standing on a ground plane in front of walls,
seen by a camera at a random height, pitch and yaw, lit by a sun with cast shadows. Colours are
drawn per object from one palette whatever its class, so colour alone does not give the class.
Use it to check that the demo does not depend on our generator's quirks::

    python examples/blocks_world.py blocks --train 1000 --test 100 --size 96x128 --seed 0
    geomprompt demo --data blocks --out demo_blocks

Layout written: ``RGB/<name>.jpg``, ``Depth/<name>.png`` (8-bit, per-image min-max, near = 0),
``labels/<name>.png`` (uint8, classes 1..5, 0 = unlabelled), ``train.txt``, ``test.txt``
(``RGB/<name>.jpg`` per line) and ``classes.txt``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

CLASSES = ("floor", "wall", "box", "pillar", "ball")
FLOOR, WALL, BOX, PILLAR, BALL = range(1, 6)
PALETTE = np.array(
    [[0.8, 0.3, 0.3], [0.3, 0.7, 0.3], [0.3, 0.4, 0.8], [0.8, 0.8, 0.4], [0.7, 0.5, 0.8],
     [0.5, 0.8, 0.8], [0.9, 0.6, 0.3], [0.6, 0.6, 0.6], [0.4, 0.3, 0.2], [0.9, 0.9, 0.9]]
)  # fmt: skip


def _rays(h: int, w: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Camera origin ``(3,)`` and unit ray directions ``(h*w, 3)`` in world space (y up)."""
    f = w * rng.uniform(0.75, 1.0)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    d = np.stack([(u + 0.5 - w / 2) / f, -(v + 0.5 - h / 2) / f, np.ones_like(u)], -1)
    pitch, yaw = -np.radians(rng.uniform(12, 32)), np.radians(rng.uniform(-25, 25))
    rx = np.array(
        [[1, 0, 0], [0, np.cos(pitch), np.sin(pitch)], [0, -np.sin(pitch), np.cos(pitch)]]
    )
    ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    d = d.reshape(-1, 3) @ (ry @ rx).T
    return np.array([0.0, rng.uniform(1.1, 1.9), 0.0]), d / np.linalg.norm(d, axis=1, keepdims=True)


def _scene(rng: np.random.Generator) -> list[dict]:
    """Primitives: walls, then 3-8 objects standing on the floor in front of the camera."""
    depth = rng.uniform(5.0, 8.0)
    prims = [
        {"kind": "plane", "axis": 2, "at": depth, "cls": WALL},
        {"kind": "plane", "axis": 0, "at": -rng.uniform(2.5, 4.0), "cls": WALL},
        {"kind": "plane", "axis": 0, "at": rng.uniform(2.5, 4.0), "cls": WALL},
    ]
    for _ in range(rng.integers(3, 9)):
        x, z = rng.uniform(-2.2, 2.2), rng.uniform(1.8, depth - 0.6)
        kind = rng.choice(["box", "pillar", "ball"])
        if kind == "box":
            size = rng.uniform([0.3, 0.2, 0.3], [1.2, 1.3, 1.0])
            prims.append({"kind": "box", "c": np.array([x, size[1] / 2, z]), "half": size / 2,
                          "yaw": rng.uniform(0, np.pi), "cls": BOX})  # fmt: skip
        elif kind == "pillar":
            prims.append({"kind": "cyl", "c": np.array([x, 0.0, z]), "r": rng.uniform(0.12, 0.4),
                          "h": rng.uniform(0.8, 2.5), "cls": PILLAR})  # fmt: skip
        else:
            r = rng.uniform(0.15, 0.55)
            prims.append({"kind": "ball", "c": np.array([x, r, z]), "r": r, "cls": BALL})
    return prims


def _hit(p: dict, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray parameter ``t`` (inf when missed) ``(N,)`` and unit normals ``(N,3)`` for rays
    ``o + t*d`` with origins and directions ``(N,3)``."""
    n = len(d)
    t, normal = np.full(n, np.inf), np.zeros((n, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        if p["kind"] == "plane":
            a = p["axis"]
            tt = (p["at"] - o[:, a]) / d[:, a]
            ok = tt > 1e-6
            t[ok] = tt[ok]
            normal[:, a] = -np.sign(p["at"] - o[:, a])
        elif p["kind"] == "ball":
            oc = o - p["c"]
            b = (d * oc).sum(1)
            disc = b * b - ((oc * oc).sum(1) - p["r"] ** 2)
            ok = disc > 0
            tt = -b - np.sqrt(np.where(ok, disc, 0))
            ok &= tt > 1e-6
            t[ok] = tt[ok]
            normal[ok] = (o[ok] + t[ok, None] * d[ok] - p["c"]) / p["r"]
        elif p["kind"] == "cyl":
            ox, oz = o[:, 0] - p["c"][0], o[:, 2] - p["c"][2]
            a = d[:, 0] ** 2 + d[:, 2] ** 2
            b = ox * d[:, 0] + oz * d[:, 2]
            disc = b * b - a * (ox * ox + oz * oz - p["r"] ** 2)
            ok = (disc > 0) & (a > 1e-12)
            tt = (-b - np.sqrt(np.where(ok, disc, 0))) / np.where(a > 1e-12, a, 1)
            y = o[:, 1] + tt * d[:, 1]
            ok &= (tt > 1e-6) & (y >= 0) & (y <= p["h"])
            t[ok] = tt[ok]
            normal[ok, 0] = (ox[ok] + t[ok] * d[ok, 0]) / p["r"]
            normal[ok, 2] = (oz[ok] + t[ok] * d[ok, 2]) / p["r"]
            tc = (p["h"] - o[:, 1]) / d[:, 1]  # the top cap
            xc, zc = ox + tc * d[:, 0], oz + tc * d[:, 2]
            cap = (tc > 1e-6) & (xc * xc + zc * zc <= p["r"] ** 2) & (tc < t)
            t[cap] = tc[cap]
            normal[cap] = [0.0, 1.0, 0.0]
        else:  # a box rotated about the vertical axis: slabs in its own frame
            c, s = np.cos(p["yaw"]), np.sin(p["yaw"])
            rot = np.array([[c, 0, -s], [0, 1, 0], [s, 0, c]])
            lo, ld = (o - p["c"]) @ rot.T, d @ rot.T
            t1, t2 = (-p["half"] - lo) / ld, (p["half"] - lo) / ld
            tmin, tmax = np.fmin(t1, t2), np.fmax(t1, t2)
            near, far = tmin.max(1), tmax.min(1)
            ok = (near <= far) & (near > 1e-6)
            t[ok] = near[ok]
            face = tmin.argmax(1)
            local = np.zeros((n, 3))
            local[np.arange(n), face] = -np.sign(ld[np.arange(n), face])
            normal[ok] = (local @ rot)[ok]
    return t, normal


def _cast(prims: list[dict], o: np.ndarray, d: np.ndarray, objects_only: bool = False):
    """Nearest hit over the primitives and the floor: t, normals, class, primitive index."""
    n = len(d)
    t = np.full(n, np.inf)
    if not objects_only:
        with np.errstate(divide="ignore", invalid="ignore"):
            tf = -o[:, 1] / d[:, 1]
        t = np.where(tf > 1e-6, tf, np.inf)
    normal = np.tile([0.0, 1.0, 0.0], (n, 1))
    cls, idx = np.full(n, FLOOR), np.full(n, -1)
    for i, p in enumerate(prims):
        if objects_only and p["kind"] == "plane":
            continue
        tp, nrm = _hit(p, o, d)
        closer = tp < t
        t[closer], normal[closer], cls[closer], idx[closer] = tp[closer], nrm[closer], p["cls"], i
    return t, normal, cls, idx


def render(h: int, w: int, rng: np.random.Generator):
    """One scene: RGB ``(h,w,3)`` uint8, depth ``(h,w)`` uint8 (near = 0), label ``(h,w)`` uint8."""
    o, d = _rays(h, w, rng)
    prims = _scene(rng)
    origins = np.tile(o, (len(d), 1))
    t, normal, cls, idx = _cast(prims, origins, d)
    t = np.minimum(t, 30.0)
    p = origins + t[:, None] * d
    sun = np.array([rng.uniform(-0.6, 0.6), 1.0, rng.uniform(-0.8, -0.2)])
    sun /= np.linalg.norm(sun)
    lit = np.clip(normal @ sun, 0, 1)
    ts, *_ = _cast(prims, p + 1e-3 * normal, np.tile(sun, (len(d), 1)), objects_only=True)
    shade = np.where(np.isfinite(ts), 0.0, 1.0)
    albedo = PALETTE[rng.integers(0, len(PALETTE), len(prims) + 1)]
    base = albedo[np.where(idx >= 0, idx, len(prims))]
    stripes = 0.85 + 0.15 * np.sign(np.sin(p[:, 0] * rng.uniform(2, 6)) * np.sin(p[:, 2] * 4))
    base = base * np.where(cls == FLOOR, stripes, 1.0)[:, None]
    ambient = rng.uniform(0.25, 0.45)
    rgb = base * (ambient + (1 - ambient) * lit * shade)[:, None]
    rgb = rgb * rng.uniform(0.7, 1.1) + rng.normal(0, 0.02, rgb.shape)
    rgb = (np.clip(rgb, 0, 1) * 255).reshape(h, w, 3).astype(np.uint8)
    axis = d.reshape(h, w, 3)[h // 2, w // 2]
    z = ((p - o) @ (axis / np.linalg.norm(axis))).reshape(h, w)
    depth = np.round((z - z.min()) / max(z.max() - z.min(), 1e-6) * 255).astype(np.uint8)
    return rgb, depth, cls.reshape(h, w).astype(np.uint8)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out")
    ap.add_argument("--train", type=int, default=1000)
    ap.add_argument("--test", type=int, default=100)
    ap.add_argument("--size", default="96x128", help="HxW")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    h, w = (int(v) for v in args.size.lower().split("x"))
    root = Path(args.out)
    for sub in ("RGB", "Depth", "labels"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    (root / "classes.txt").write_text("\n".join(CLASSES) + "\n")
    for split, count in (("train", args.train), ("test", args.test)):
        names = []
        for i in range(count):
            rng = np.random.default_rng([args.seed, 0 if split == "train" else 1, i])
            rgb, depth, label = render(h, w, rng)
            name = f"{split}_{i:06d}"
            cv2.imwrite(str(root / "RGB" / f"{name}.jpg"), rgb[..., ::-1])
            cv2.imwrite(str(root / "Depth" / f"{name}.png"), depth)
            cv2.imwrite(str(root / "labels" / f"{name}.png"), label)
            names.append(f"RGB/{name}.jpg")
        (root / f"{split}.txt").write_text("\n".join(names) + "\n")
    print(f"wrote {args.train} train + {args.test} test scenes to {root}")


if __name__ == "__main__":
    main()

"""Scene description for the procedural RGB-D room generator: camera, materials, primitives.

World frame: metres, ``y`` up, the room spans ``[0, W] x [0, H] x [0, D]`` in ``(x, y, z)``.
Every visible surface has a *surface id*: ids 0..5 are the room's floor, ceiling and four walls
(:data:`ROOM_SURFACES`), then one id per box, then one per cylinder. Per-surface tables give the
class label (0 = unlabelled), material and object id that shading and labelling look up.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Class names of the synthetic dataset; label PNG value ``k`` is ``SYNTH_CLASSES[k-1]``.
SYNTH_CLASSES: tuple[str, ...] = (
    "wall",
    "floor",
    "ceiling",
    "bed",
    "cabinet",
    "table",
    "chair",
    "sofa",
    "shelf",
    "nightstand",
    "picture",
    "lamp",
)

#: Label value of each class name (1-based, 0 = unlabelled).
LABEL: dict[str, int] = {name: i + 1 for i, name in enumerate(SYNTH_CLASSES)}

#: Room surfaces in surface-id order: floor (y=0), ceiling (y=H), walls x=0, x=W, z=0, z=D.
ROOM_SURFACES: tuple[str, ...] = ("floor", "ceiling", "wall_x0", "wall_x1", "wall_z0", "wall_z1")


@dataclass
class Camera:
    """A pinhole camera: position and orthonormal basis (right, up, forward) in world space.

    Pixel ``(i, j)`` (row, column) looks along ``forward + a * right - b * up`` with
    ``a = (j + 0.5 - cx) / fx`` and ``b = (i + 0.5 - cy) / fy``; the ray parameter of a hit along
    that unnormalised direction is then the camera-z depth.
    """

    position: np.ndarray
    right: np.ndarray
    up: np.ndarray
    forward: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    height: int
    width: int

    def rays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-pixel ray direction components ``(dx, dy, dz)``, each ``(H*W,)`` float32,
        row-major."""
        f32 = np.float32
        a = ((np.arange(self.width, dtype=f32) + f32(0.5 - self.cx)) / f32(self.fx))[None, :]
        b = ((np.arange(self.height, dtype=f32) + f32(0.5 - self.cy)) / f32(self.fy))[:, None]
        f, r, u = (v.astype(f32) for v in (self.forward, self.right, self.up))
        return tuple((f[k] + a * r[k] - b * u[k]).ravel() for k in range(3))

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World points ``(..., 3)`` -> (column, row, camera z), continuous pixel coordinates."""
        rel = points - self.position
        x = rel @ self.right
        y = rel @ self.up
        z = rel @ self.forward
        zs = np.where(z > 1e-6, z, 1e-6)
        col = self.cx + self.fx * x / zs - 0.5
        row = self.cy - self.fy * y / zs - 0.5
        return col, row, z


@dataclass
class Material:
    """A procedural surface material (see :mod:`.textures` for the texture kinds).

    Attributes:
        kind: texture kind (``textures.PLAIN``, ``WOOD``, ...).
        color_a: main linear RGB albedo ``(3,)``.
        color_b: second colour (stripes, grain, grout, palette) ``(3,)``.
        scale: spatial frequency of the pattern (cycles per metre).
        angle: pattern orientation (radians) in the surface's (u, v) plane.
        contrast: noise amplitude.
        offset: noise-bank offset ``(2,)`` so that two materials do not share a noise field.
        emissive: if true, shading adds a constant glow (lamp shades).
        finish: ``""``, ``"shiny"`` (metal) or ``"glass"`` (window panes): where a depth
            sensor loses its signal (:mod:`.sensor`).
    """

    kind: int
    color_a: np.ndarray
    color_b: np.ndarray
    scale: float = 2.0
    angle: float = 0.0
    contrast: float = 0.2
    offset: np.ndarray = field(default_factory=lambda: np.zeros(2, np.float32))
    emissive: bool = False
    finish: str = ""

    def jittered(self, rng: np.random.Generator, amount: float = 0.15) -> Material:
        """The same texture with the albedo scaled by ``U(1-amount, 1+amount)`` (a copy)."""
        k = rng.uniform(1 - amount, 1 + amount)
        return Material(
            self.kind,
            np.clip(self.color_a * k, 0, 1),
            np.clip(self.color_b * k, 0, 1),
            self.scale,
            self.angle,
            self.contrast,
            self.offset.copy(),
            self.emissive,
            self.finish,
        )


@dataclass
class Footprint:
    """The floor footprint of a standing object, for contact shadows: an oriented rectangle."""

    center: np.ndarray  # (2,) x, z
    half: np.ndarray  # (2,) half width along local x, half depth along local z
    yaw: float
    height: float
    obj: int


@dataclass
class Scene:
    """Everything the renderer needs. Built by :class:`SceneBuilder`."""

    room: np.ndarray  # (3,) W, H, D
    camera: Camera
    materials: list[Material]
    room_material: np.ndarray  # (6,) material id per room surface
    box_center: np.ndarray  # (M, 3)
    box_half: np.ndarray  # (M, 3)
    box_yaw: np.ndarray  # (M,)
    cyl_center: np.ndarray  # (K, 2) x, z
    cyl_radius: np.ndarray  # (K,)
    cyl_y: np.ndarray  # (K, 2) bottom, top
    surf_label: np.ndarray  # (6 + M + K,) uint8
    surf_material: np.ndarray  # (6 + M + K,) int
    surf_obj: np.ndarray  # (6 + M + K,) int, -1 for the room
    footprints: list[Footprint]
    light_pos: np.ndarray  # (3,)
    light_color: np.ndarray  # (3,)
    light_power: float
    fill_dir: np.ndarray  # (3,) unit vector towards the fill light
    fill_power: float
    ambient: float


def yaw_matrix(yaw: float) -> np.ndarray:
    """Rotation about +y mapping local to world: ``world = R @ local``."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


class SceneBuilder:
    """Collects primitives object by object, then freezes them into a :class:`Scene`."""

    def __init__(self, room: np.ndarray) -> None:
        self.room = np.asarray(room, dtype=np.float64)
        self.materials: list[Material] = []
        self._boxes: list[tuple[np.ndarray, np.ndarray, float, int, int, int]] = []
        self._cyls: list[tuple[np.ndarray, float, float, float, int, int, int]] = []
        self.footprints: list[Footprint] = []
        self.n_objects = 0

    def add_material(self, material: Material) -> int:
        self.materials.append(material)
        return len(self.materials) - 1

    def new_object(self) -> int:
        self.n_objects += 1
        return self.n_objects - 1

    def box(
        self,
        center: np.ndarray,
        half: np.ndarray,
        yaw: float,
        label: int,
        material: int,
        obj: int,
    ) -> None:
        """Add a box (world centre, half sizes along its local axes, rotation about y)."""
        self._boxes.append(
            (np.asarray(center, float), np.asarray(half, float), yaw, label, material, obj)
        )

    def cylinder(
        self,
        center_xz: np.ndarray,
        radius: float,
        y0: float,
        y1: float,
        label: int,
        material: int,
        obj: int,
    ) -> None:
        """Add a vertical cylinder from height ``y0`` to ``y1``."""
        self._cyls.append((np.asarray(center_xz, float), radius, y0, y1, label, material, obj))

    def build(self, camera: Camera, room_material: np.ndarray, lights: dict) -> Scene:
        boxes, cyls = self._boxes, self._cyls
        m, k = len(boxes), len(cyls)
        room_labels = [LABEL["floor"], LABEL["ceiling"]] + [LABEL["wall"]] * 4
        surf_label = np.array(room_labels + [b[3] for b in boxes] + [c[4] for c in cyls], np.uint8)
        surf_material = np.array(
            list(room_material) + [b[4] for b in boxes] + [c[5] for c in cyls], np.int64
        )
        surf_obj = np.array([-1] * 6 + [b[5] for b in boxes] + [c[6] for c in cyls], np.int64)
        return Scene(
            room=self.room,
            camera=camera,
            materials=self.materials,
            room_material=np.asarray(room_material, np.int64),
            box_center=np.array([b[0] for b in boxes], np.float32).reshape(m, 3),
            box_half=np.array([b[1] for b in boxes], np.float32).reshape(m, 3),
            box_yaw=np.array([b[2] for b in boxes], np.float32).reshape(m),
            cyl_center=np.array([c[0] for c in cyls], np.float32).reshape(k, 2),
            cyl_radius=np.array([c[1] for c in cyls], np.float32).reshape(k),
            cyl_y=np.array([[c[2], c[3]] for c in cyls], np.float32).reshape(k, 2),
            surf_label=surf_label,
            surf_material=surf_material,
            surf_obj=surf_obj,
            footprints=self.footprints,
            **lights,
        )

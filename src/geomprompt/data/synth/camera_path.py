"""Smooth camera paths through a synthetic room: a slow pan and dolly with a little hand jitter.

The path starts at the room's sampled camera (:func:`~geomprompt.data.synth.layout.make_camera`)
and moves as a slowly panning, gently dollying robot camera does: the yaw swings back and forth
(amplitude 0.15-0.4 rad, period 8-16 s), the camera rolls forward and back along its viewing
direction (up to 0.3 m, never behind the front wall) and sways sideways (a few cm), and a small
jitter (sums of sines of about 1 cm and 0.3 degree at 0.5-2 Hz) is added on top. Every term is
a sine of time, so the motion is smooth at any frame rate and bounded over long sequences; it
stays inside the floor area the layout keeps free around the camera. All draws come from the
generator passed in.

Part of geomprompt, a reimplementation of the paper "GeomPrompt" (MIT licence); this generator is
our own (no original counterpart).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from geomprompt.data.synth.scene import Camera

__all__ = ["CameraPath", "Intrinsics", "sample_path"]

#: The horizontal field of view of every sequence camera (degrees).
SEQUENCE_HFOV = 60.0
#: Closest the path comes to the room's walls (metres).
_WALL_MARGIN = 0.12


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in OpenCV's convention (pixel centres at integer coordinates).

    The renderer's :class:`~geomprompt.data.synth.scene.Camera` puts pixel centres at ``+0.5``,
    so its ``cx``, ``cy`` are these plus 0.5.
    """

    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def for_size(cls, height: int, width: int) -> Intrinsics:
        """The fixed intrinsics of ``height x width`` sequence frames (:data:`SEQUENCE_HFOV`)."""
        f = round(width / (2 * np.tan(np.deg2rad(SEQUENCE_HFOV) / 2)), 4)
        return cls(f, f, (width - 1) / 2, (height - 1) / 2)


def _angles(cam: Camera) -> tuple[float, float, float]:
    """``(yaw, pitch, roll)`` of a camera built like :func:`make_camera` builds it."""
    f = cam.forward
    yaw = float(np.arctan2(f[0], f[2]))
    pitch = float(np.arcsin(np.clip(f[1], -1.0, 1.0)))
    right0 = np.array([np.cos(yaw), 0.0, -np.sin(yaw)])
    up0 = np.cross(f, right0)
    roll = float(np.arctan2(cam.right @ up0, cam.right @ right0))
    return yaw, pitch, roll


def _basis(yaw: float, pitch: float, roll: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right, up and forward unit vectors (the same construction as :func:`make_camera`)."""
    fwd = np.array([np.sin(yaw) * np.cos(pitch), np.sin(pitch), np.cos(yaw) * np.cos(pitch)])
    right = np.array([np.cos(yaw), 0.0, -np.sin(yaw)])
    up = np.cross(fwd, right)
    right, up = np.cos(roll) * right + np.sin(roll) * up, -np.sin(roll) * right + np.cos(roll) * up
    return right, up, fwd


@dataclass
class CameraPath:
    """A camera moving through a room: :meth:`at` gives the camera at time ``t`` seconds."""

    start: Camera
    yaw0: float
    pitch0: float
    roll0: float
    pan: tuple[float, float, float]  # amplitude (rad), angular frequency (rad/s), sign
    dolly: tuple[float, float]  # amplitude (m), angular frequency (rad/s)
    sway: tuple[float, float, float]  # amplitude (m), angular frequency (rad/s), phase
    jitter: np.ndarray  # (5, 3): per term (x, y, z, yaw, pitch) amplitude, frequency, phase

    def _wobble(self, k: int, t: float) -> float:
        amp, freq, phase = self.jitter[k]
        return float(amp * (np.sin(freq * t + phase) - np.sin(phase)))

    def at(self, t: float) -> Camera:
        """The camera ``t`` seconds after the start (same intrinsics, image size)."""
        amp, w, sign = self.pan
        yaw = self.yaw0 + sign * amp * np.sin(w * t) + self._wobble(3, t)
        pitch = self.pitch0 + self._wobble(4, t)
        right, up, fwd = _basis(yaw, pitch, self.roll0)
        heading = np.array([np.sin(self.yaw0), 0.0, np.cos(self.yaw0)])
        side = np.array([np.cos(self.yaw0), 0.0, -np.sin(self.yaw0)])
        d_amp, d_w = self.dolly
        s_amp, s_w, s_phase = self.sway
        pos = (
            self.start.position
            + heading * d_amp * np.sin(d_w * t)
            + side * s_amp * (np.sin(s_w * t + s_phase) - np.sin(s_phase))
            + np.array([self._wobble(k, t) for k in range(3)])
        )
        return replace(self.start, position=pos, right=right, up=up, forward=fwd)


def sample_path(
    rng: np.random.Generator, start: Camera, room: np.ndarray, intrinsics: Intrinsics
) -> CameraPath:
    """Draw a path from ``start`` (its pose), with the sequence's fixed ``intrinsics``."""
    cam = replace(
        start,
        fx=intrinsics.fx,
        fy=intrinsics.fy,
        cx=intrinsics.cx + 0.5,
        cy=intrinsics.cy + 0.5,
    )
    yaw, pitch, roll = _angles(cam)
    pan = (
        float(rng.uniform(0.15, 0.4)),
        float(2 * np.pi / rng.uniform(8.0, 16.0)),
        float(rng.choice([-1.0, 1.0])),
    )
    # never behind the front wall (z = 0) nor the side walls, given the heading's z and x parts
    heading = np.array([np.sin(yaw), np.cos(yaw)])
    room_xz = np.array([room[0], room[2]])
    pos_xz = np.array([cam.position[0], cam.position[2]])
    reach = np.minimum(pos_xz, room_xz - pos_xz) - _WALL_MARGIN - 0.1
    limit = float(np.min(reach / np.maximum(np.abs(heading), 1e-6)))
    d_amp = float(min(rng.uniform(0.1, 0.3), max(limit, 0.0)))
    dolly = (d_amp * float(rng.choice([-1.0, 1.0])), float(2 * np.pi / rng.uniform(6.0, 12.0)))
    sway = (
        float(rng.uniform(0.02, 0.06)),
        float(2 * np.pi / rng.uniform(4.0, 9.0)),
        float(rng.uniform(0, 2 * np.pi)),
    )
    amp = np.array([0.01, 0.006, 0.01, 0.005, 0.004]) * rng.uniform(0.5, 1.0, 5)
    freq = 2 * np.pi * rng.uniform(0.5, 2.0, 5)
    jitter = np.stack([amp, freq, rng.uniform(0, 2 * np.pi, 5)], axis=1)
    return CameraPath(cam, yaw, pitch, roll, pan, dolly, sway, jitter)

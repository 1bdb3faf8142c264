"""Depth file formats by name: how each public RGB-D dataset (and each sensor convention) stores
depth, decoded to ``(H, W)`` float32 metres with NaN holes.

=============== ============================ ===========================================
name            stored                       metres
=============== ============================ ===========================================
``mm``          16-bit integers              ``v / 1000`` (RealSense, Azure Kinect, ROS
                                             ``16UC1``)
``m``           floats                       ``v`` (ROS ``32FC1``, float TIFF / EXR)
``tum``         16-bit PNG                   ``v / 5000`` (TUM RGB-D: "a pixel value of
                                             5000 corresponds to a distance of 1 m")
``sunrgbd-raw`` 16-bit PNG                   millimetres with the 16 bits rotated right
                                             by 3: ``((v >> 3) | (v << 13)) / 1000``
                                             (SUN RGB-D toolbox, ``read3dPoints.m``)
``nyu-raw``     16-bit PGM, Kinect disparity ``351.3 / (1092.5 - v)``, ``v = 2047``
                                             invalid (NYU Depth v2 toolbox,
                                             ``depth_rel2depth_abs.m``); the raw files
                                             are little-endian against the PGM
                                             standard: the byte order whose values fit
                                             the 11-bit disparity is used
``redwood``     16-bit PNG                   ``v / 1000`` (Redwood / Open3D RGB-D
                                             scans: millimetres)
``minmax8``     8-bit grey                   none: already the segmenter's encoding
                                             (per-image min-max, near = 0), fed as stored
=============== ============================ ===========================================

0 (and NaN, inf, 2047 for ``nyu-raw``) are holes. Every decoded file is also checked to be depth
an indoor RGB-D sensor measures (:func:`implausible`: most pixels between 0.1 m and 10 m);
:func:`range_note` says when it is not, naming the formats under which the same file would be.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "FORMATS",
    "INDOOR_RANGE_M",
    "DepthFormat",
    "check_format",
    "decode_format",
    "fitting_formats",
    "implausible",
    "range_note",
]

#: The range an indoor RGB-D sensor measures most of its pixels in (metres).
INDOOR_RANGE_M = (0.1, 10.0)
#: Kinect v1 disparity: 11 bits, 2047 = no measurement; ``m = A / (B - v)``.
_NYU_A, _NYU_B, _NYU_INVALID = 351.3, 1092.5, 2047


def _wide_int(d: np.ndarray, name: str) -> np.ndarray:
    if not (np.issubdtype(d.dtype, np.integer) and d.dtype.itemsize > 1):
        kind = "8-bit" if d.dtype.itemsize == 1 else str(d.dtype)
        hint = " (already encoded: --depth-format minmax8)" if d.dtype == np.uint8 else ""
        raise ValueError(f"is {kind} depth, but the format {name} stores 16-bit integers{hint}")
    if d.size and (int(d.min()) < 0 or int(d.max()) > 65535):
        raise ValueError(f"has values {d.min()}..{d.max()} outside the 16-bit range of {name}")
    return d.astype(np.uint16)


def _scaled(per_metre: float, name: str) -> Callable[[np.ndarray], np.ndarray]:
    def decode(d: np.ndarray) -> np.ndarray:
        return _wide_int(d, name).astype(np.float32) / np.float32(per_metre)

    return decode


def _metres(d: np.ndarray) -> np.ndarray:
    if not np.issubdtype(d.dtype, np.floating):
        raise ValueError(
            f"is {d.dtype} depth, but the format m stores float metres (integers: "
            "--depth-format mm, tum, ...)"
        )
    return d.astype(np.float32)


def _sun(d: np.ndarray) -> np.ndarray:
    v = _wide_int(d, "sunrgbd-raw")
    mm = (v >> 3) | (v << 13)  # uint16 arithmetic: the rotation right by 3 of 16 bits
    return mm.astype(np.float32) / np.float32(1000.0)


def _nyu(d: np.ndarray) -> np.ndarray:
    v = _wide_int(d, "nyu-raw")
    if v.size and int(v.max()) > _NYU_INVALID:
        v = v.byteswap()
        if int(v.max()) > _NYU_INVALID:
            raise ValueError(
                "holds values above 2047 in either byte order: not raw Kinect disparity "
                "(nyu-raw); the NYU Depth v2 labelled set's depth is metres (--depth-format m)"
            )
    raw = v.astype(np.float32)
    with np.errstate(divide="ignore"):
        metres = np.float32(_NYU_A) / (np.float32(_NYU_B) - raw)
    metres[(v == _NYU_INVALID) | (raw >= _NYU_B)] = np.nan
    return metres


@dataclass(frozen=True)
class DepthFormat:
    """A depth file format: its ``name``, what it is (``source``) and ``decode`` (stored array
    -> ``(H, W)`` float32 metres, 0/NaN/inf holes; ``None`` for the 8-bit encoding)."""

    name: str
    source: str
    decode: Callable[[np.ndarray], np.ndarray] | None


#: Every format, by name (``--depth-format``, ``read_depth(..., depth_format=)``).
FORMATS: dict[str, DepthFormat] = {
    f.name: f
    for f in (
        DepthFormat("mm", "16-bit millimetres (RealSense, Azure Kinect, ROS 16UC1)",
                    _scaled(1000.0, "mm")),
        DepthFormat("m", "float metres (ROS 32FC1, float TIFF)", _metres),
        DepthFormat("tum", "TUM RGB-D: 16-bit, 5000 units per metre", _scaled(5000.0, "tum")),
        DepthFormat("sunrgbd-raw", "SUN RGB-D raw: 16-bit millimetres, bits rotated right by 3",
                    _sun),
        DepthFormat("nyu-raw", "NYU Depth v2 raw: 16-bit PGM of Kinect disparity", _nyu),
        DepthFormat("redwood", "Redwood / Open3D scans: 16-bit millimetres",
                    _scaled(1000.0, "redwood")),
        DepthFormat("minmax8", "8-bit, per-image min-max, near = 0 (already encoded)", None),
    )
}  # fmt: skip


def check_format(name: str) -> DepthFormat:
    """The format ``name``, or a ``ValueError`` naming the known ones."""
    if name not in FORMATS:
        raise ValueError(
            f"--depth-format {name!r} is not known: choose one of {', '.join(FORMATS)}"
        )
    return FORMATS[name]


def decode_format(stored: np.ndarray, name: str) -> np.ndarray:
    """``stored`` (a depth file's array) in format ``name`` -> ``(H, W)`` float32 metres, NaN
    holes. ``ValueError`` (text to follow the file's name) when the array is not of the format:
    a dtype it does not store, values out of its range, more than one channel."""
    from geomprompt.depth_encoding import metric_depth

    fmt = check_format(name)
    if fmt.decode is None:
        raise ValueError("minmax8 depth is already encoded: it holds no metres")
    d = np.asarray(stored)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[..., 0]
    if d.ndim != 2:
        raise ValueError(f"has shape {d.shape}: depth is one channel, (H, W)")
    return metric_depth(fmt.decode(d), 1.0)


def implausible(metres: np.ndarray) -> str | None:
    """What makes ``metres`` unlike indoor RGB-D depth (no valid pixel, or most valid pixels
    outside :data:`INDOOR_RANGE_M`), or ``None``."""
    m = np.asarray(metres)
    v = m[np.isfinite(m) & (m > 0)]
    if v.size == 0:
        return "no pixel holds depth"
    lo, hi = INDOOR_RANGE_M
    for share, where in (
        ((v > hi).mean(), f"beyond {hi:g} m"),
        ((v < lo).mean(), f"below {lo:g} m"),
    ):
        if share > 0.5:
            return f"{share:.0%} of its pixels lie {where} (median {np.median(v):.2f} m)"
    return None


def fitting_formats(stored: np.ndarray, exclude: str | None = None) -> list[str]:
    """The formats under which ``stored`` decodes to plausible indoor depth (``redwood``, the
    same decoding as ``mm``, is left out)."""
    out = []
    for name, fmt in FORMATS.items():
        if name in (exclude, "redwood") or fmt.decode is None:
            continue
        try:
            if implausible(decode_format(stored, name)) is None:
                out.append(name)
        except ValueError:
            continue
    return out


def range_note(stored: np.ndarray, metres: np.ndarray, read_as: str, what: str) -> str | None:
    """The warning for ``what`` (a file) whose ``metres``, read as ``read_as`` (a format or a
    unit), are implausible; ``None`` when plausible."""
    why = implausible(metres)
    if why is None:
        return None
    fits = fitting_formats(stored, exclude=read_as)
    hint = (f"it reads as indoor depth with --depth-format {' or '.join(fits)}" if fits else
            "no known format reads it as indoor depth; check the file")  # fmt: skip
    return f"{what} read as {read_as}: {why}, unlike an indoor RGB-D sensor; {hint}"

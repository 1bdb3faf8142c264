"""Decoding ``sensor_msgs/Image``, ``sensor_msgs/CompressedImage`` and
``sensor_msgs/CameraInfo`` messages into arrays.

``Image`` encodings: colour ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``; depth ``16UC1``
/ ``mono16`` (millimetres unless ``--depth-scale``) and ``32FC1`` (metres). Rows are read with
the message's ``step`` (row padding skipped) and ``is_bigendian``. ``CompressedImage``: JPEG or
PNG through OpenCV (colour), 16-bit PNG and ``compressedDepth`` PNG (depth).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geomprompt.recordings.bag import RecordingError

__all__ = [
    "COLOUR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "camera_of",
    "decode_colour",
    "decode_depth_message",
    "image_encoding",
    "stamp_ns",
]

#: ``encoding -> (dtype, channels)`` of the colour images read.
COLOUR_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3), "bgr8": ("u1", 3), "rgba8": ("u1", 4), "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
}  # fmt: skip
#: ``encoding -> (dtype, channels)`` of the depth images read.
DEPTH_ENCODINGS: dict[str, tuple[str, int]] = {
    "16uc1": ("u2", 1), "mono16": ("u2", 1), "32fc1": ("f4", 1),
}  # fmt: skip

_SHOWN = {"16uc1": "16UC1", "32fc1": "32FC1"}


def stamp_ns(msg: Any, log_ns: int) -> int:
    """The header stamp in ns, or the receive time ``log_ns`` when the stamp is 0."""
    header = getattr(msg, "header", None)
    if header is None:
        return log_ns
    t = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    return t if t > 0 else log_ns


def image_encoding(msg: Any) -> str:
    """``Image.encoding``, or ``CompressedImage.format`` (e.g. ``jpeg``)."""
    return str(getattr(msg, "encoding", None) or getattr(msg, "format", "") or "?")


def _raw_array(msg: Any, table: dict[str, tuple[str, int]], what: str) -> np.ndarray:
    """An ``Image`` -> ``(H, W, C)`` array of its encoding's dtype, honouring step/endianness."""
    enc = str(msg.encoding).lower()
    if enc not in table:
        names = ", ".join(_SHOWN.get(k, k) for k in table)
        raise RecordingError(
            f"{what} encoding {msg.encoding!r} is not supported: supported are {names}"
        )
    kind, ch = table[enc]
    dtype = np.dtype(kind).newbyteorder(">" if msg.is_bigendian else "<")
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * ch * dtype.itemsize
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data,
                         np.uint8)  # fmt: skip
    if step < row or data.size < h * step - (step - row):
        raise RecordingError(
            f"{what} message of {h}x{w} {msg.encoding} holds {data.size} bytes (step {step}): "
            "the message is cut or its step is wrong"
        )
    if data.size < h * step:
        data = np.concatenate([data, np.zeros(h * step - data.size, np.uint8)])
    rows = data[: h * step].reshape(h, step)[:, :row]
    return np.ascontiguousarray(rows).view(dtype).reshape(h, w, ch).astype(dtype.newbyteorder("="))


def _decompress(msg: Any, flags: int) -> np.ndarray:
    import cv2

    data = np.frombuffer(bytes(msg.data), np.uint8)
    if "compresseddepth" in str(msg.format).lower():
        data = data[12:]  # the compressed-depth header (format, two quantisation floats)
    img = cv2.imdecode(data, flags)
    if img is None:
        raise RecordingError(f"cannot decode a CompressedImage of format {msg.format!r}")
    return img


def decode_colour(msg: Any, msgtype: str) -> np.ndarray:
    """A colour ``Image`` / ``CompressedImage`` -> ``(H, W, 3)`` uint8 RGB."""
    import cv2

    if msgtype.endswith("CompressedImage"):
        bgr = _decompress(msg, cv2.IMREAD_COLOR)
        return np.ascontiguousarray(bgr[..., ::-1])
    a = _raw_array(msg, COLOUR_ENCODINGS, "colour")
    enc = str(msg.encoding).lower()
    if a.shape[2] == 1:
        return np.repeat(a, 3, axis=2)
    rgb = a[..., :3]
    return np.ascontiguousarray(rgb[..., ::-1] if enc.startswith("bgr") else rgb)


def decode_depth_message(msg: Any, msgtype: str) -> np.ndarray:
    """A depth ``Image`` / ``CompressedImage`` -> ``(H, W)`` stored values (uint16 or
    float32), not yet in metres (:func:`geomprompt.depth_encoding.metric_depth`)."""
    import cv2

    if msgtype.endswith("CompressedImage"):
        d = _decompress(msg, cv2.IMREAD_UNCHANGED)
        if d.ndim != 2 or d.dtype != np.uint16:
            raise RecordingError(
                f"depth CompressedImage of format {msg.format!r} decodes to {d.dtype} with shape "
                f"{d.shape}: expected a 16-bit one-channel PNG (millimetres)"
            )
        return d
    return _raw_array(msg, DEPTH_ENCODINGS, "depth")[..., 0]


def camera_of(msg: Any) -> dict[str, Any]:
    """A ``CameraInfo`` -> ``{"width", "height", "fx", "fy", "cx", "cy", "frame_id"}``."""
    k = np.asarray(getattr(msg, "k", getattr(msg, "K", np.zeros(9))), float).reshape(-1)
    return {
        "width": int(msg.width), "height": int(msg.height), "fx": float(k[0]),
        "fy": float(k[4]), "cx": float(k[2]), "cy": float(k[5]),
        "frame_id": str(msg.header.frame_id),
    }  # fmt: skip

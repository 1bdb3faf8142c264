"""Decoding ``sensor_msgs/Image``, ``sensor_msgs/CompressedImage`` and
``sensor_msgs/CameraInfo`` messages into arrays.

``Image`` encodings: colour ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8`` and the 8-bit
Bayer mosaics ``bayer_rggb8`` / ``bggr8`` / ``gbrg8`` / ``grbg8`` (demosaiced by OpenCV); depth ``16UC1``
/ ``mono16`` (millimetres unless ``--depth-scale``) and ``32FC1`` (metres). Rows are read with
the message's ``step`` (row padding skipped) and ``is_bigendian``. ``CompressedImage``: JPEG or
PNG through OpenCV (colour), 16-bit PNG and ``compressedDepth`` PNG (depth).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from geomprompt.recordings.bag import RecordingError

__all__ = [
    "BAYER_ENCODINGS",
    "COLOUR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "camera_of",
    "colour_encodings",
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
#: Bayer mosaics (8-bit) -> the OpenCV demosaicing code giving RGB. OpenCV names a pattern by
#: the second row's second and third pixels, so ROS ``bayer_rggb8`` is OpenCV's ``BayerBG``.
BAYER_ENCODINGS: dict[str, str] = {
    "bayer_rggb8": "COLOR_BayerBG2RGB", "bayer_bggr8": "COLOR_BayerRG2RGB",
    "bayer_gbrg8": "COLOR_BayerGR2RGB", "bayer_grbg8": "COLOR_BayerGB2RGB",
}  # fmt: skip
#: ``encoding -> (dtype, channels)`` of the depth images read.
DEPTH_ENCODINGS: dict[str, tuple[str, int]] = {
    "16uc1": ("u2", 1), "mono16": ("u2", 1), "32fc1": ("f4", 1),
}  # fmt: skip

_SHOWN = {"16uc1": "16UC1", "32fc1": "32FC1"}


def colour_encodings() -> list[str]:
    """The names of the ``Image`` colour encodings read, as ROS spells them."""
    return [*COLOUR_ENCODINGS, *BAYER_ENCODINGS]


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
        names += ", " + ", ".join(BAYER_ENCODINGS) if table is COLOUR_ENCODINGS else ""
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
    enc = str(msg.encoding).lower()
    if enc in BAYER_ENCODINGS:
        mosaic = _raw_array(msg, {enc: ("u1", 1)}, "colour")[..., 0]
        return cv2.cvtColor(mosaic, getattr(cv2, BAYER_ENCODINGS[enc]))
    a = _raw_array(msg, COLOUR_ENCODINGS, "colour")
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

"""The frames the app works on: a dataset test frame, or an upload checked and made usable.

An upload is read here and only here: colour with :func:`geomprompt.predict.io.read_image`,
depth as ``predict --depth`` reads it (:func:`geomprompt.predict.io.read_depth`: 8-bit as
stored, 16-bit millimetres encoded per image). What cannot be used is an :class:`InputError` whose message the page shows; what
can be repaired (an image over :data:`MAX_SIDE` pixels, a depth of another size) is repaired
and said in ``Frame.notes``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["MAX_SIDE", "Frame", "InputError", "dataset_frame", "frame_index", "upload_frame"]

from geomprompt.constants import MAX_SIDE  # larger uploads are resized to it


class InputError(ValueError):
    """An input the app cannot use; the message says what to give instead."""


@dataclass
class Frame:
    """One frame: ``rgb`` ``(H,W,3)`` uint8, ``depth`` ``(H,W)`` uint8 (near = 0) or ``None``,
    ``label`` ``(H,W)`` int64 (255 = ignore) or ``None``.

    Attributes:
        key: identifies the frame in the cache (dataset index, or a hash of the upload).
        index: the image index whose evaluation generator draws its corruptions.
        name: shown on the page.
        notes: what was repaired on the way in (resized, ...).
    """

    key: str
    rgb: np.ndarray
    depth: np.ndarray | None
    label: np.ndarray | None
    index: int = 0
    name: str = ""
    notes: list[str] = field(default_factory=list)


def frame_index(choice: Any, count: int) -> int:
    """The dataset index of a frame choice (``"3: name"``, ``"3"`` or ``3``)."""
    try:
        index = int(str(choice).split(":", 1)[0])
    except ValueError:
        raise InputError(f"frame {choice!r}: expected one of the listed test frames") from None
    if not 0 <= index < count:
        raise InputError(f"frame {index}: the test split has frames 0..{count - 1}")
    return index


def dataset_frame(dataset: Any, choice: Any) -> Frame:
    """Frame ``choice`` of ``dataset`` (:class:`~geomprompt.data.RGBDDataset`), with its label."""
    index = frame_index(choice, len(dataset))
    sample = dataset.load(index)
    return Frame(
        f"data:{index}", sample["rgb"], sample["depth_u8"], sample["label"], index, sample["name"]
    )


def upload_frame(
    colour: str | Path | None, depth: str | Path | None = None, depth_format: str | None = None
) -> Frame:
    """An uploaded colour image (and optional depth image) as a :class:`Frame` (no label);
    ``depth_format`` names how the depth file stores depth
    (:data:`geomprompt.depth_formats.FORMATS`; ``None``: as ``predict --depth`` reads it).

    Raises:
        InputError: no colour, a file that is not an image, an image under 32 pixels, a colour
            image given as depth.
    """
    if colour is None:
        raise InputError("upload a colour image (PNG or JPEG), or pick a test frame")
    rgb, notes = _read_colour(Path(colour))
    d = None
    if depth is not None:
        d = _read_depth(Path(depth), rgb.shape[:2], notes, depth_format)
    digest = hashlib.sha1(rgb.tobytes())
    digest.update(b"" if d is None else d.tobytes())
    return Frame(f"upload:{digest.hexdigest()[:16]}", rgb, d, None, 0, Path(colour).name, notes)


def _read_colour(path: Path) -> tuple[np.ndarray, list[str]]:
    """``(H,W,3)`` uint8 RGB, at most :data:`MAX_SIDE` on a side, and the notes."""
    import cv2

    from geomprompt.predict.io import read_image
    from geomprompt.predict.pipeline import MIN_SIDE

    try:
        rgb = read_image(path)
    except ValueError:
        raise InputError(
            f"the colour upload {path.name} is not an image: give a PNG or JPEG file"
        ) from None
    notes = []
    h, w = rgb.shape[:2]
    if max(h, w) > MAX_SIDE:
        scale = MAX_SIDE / max(h, w)
        size = (max(1, round(w * scale)), max(1, round(h * scale)))
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
        notes.append(
            f"the colour image is {h}x{w} (HxW), over {MAX_SIDE} px on a side: resized to "
            f"{rgb.shape[0]}x{rgb.shape[1]}"
        )
    if min(rgb.shape[:2]) < MIN_SIDE:
        raise InputError(
            f"the colour image is {rgb.shape[0]}x{rgb.shape[1]} (HxW): both sides must be at "
            f"least {MIN_SIDE} px; give a larger image"
        )
    return rgb, notes


def _read_depth(path: Path, hw: tuple[int, int], notes: list[str],
                depth_format: str | None = None) -> np.ndarray:  # fmt: skip
    """The depth upload as ``(H,W)`` uint8 sized like the colour image (nearest-neighbour).

    Read as ``predict --depth`` reads it (:func:`geomprompt.predict.io.read_depth`): in
    ``depth_format``, else 8-bit as stored, 16-bit as millimetres and float as metres, encoded
    per image (``minmax8``), which ``notes`` says, with the warning of depth unlike an indoor
    sensor's.
    """
    import cv2

    from geomprompt.predict.io import metres_and_note, read_depth, read_depth_array

    try:
        raw = read_depth_array(path)
        d = read_depth(path, depth_format=depth_format)
        if depth_format != "minmax8" and (depth_format or raw.ndim == 2 and raw.dtype.itemsize > 1):
            note = metres_and_note(raw, path.name, depth_format)[1]
            notes += [note] if note else []
    except ValueError as err:
        if "colour" in str(err) or "format" in str(err):
            raise InputError(f"the depth upload {path.name}: {err}") from None
        raise InputError(
            f"the depth upload {path.name} is not an image: give a grey PNG (8-bit, or 16-bit "
            "millimetres)"
        ) from None
    if raw.ndim == 2 and raw.dtype != np.uint8:
        unit = depth_format or ("millimetres" if np.issubdtype(raw.dtype, np.integer) else "metres")
        notes.append(
            f"the depth upload {path.name} is {raw.dtype} depth: read as {unit} and encoded "
            "per image (near = 0, far = 255), as the segmenter was trained"
        )
    if d.shape != tuple(hw):
        notes.append(
            f"the depth is {d.shape[0]}x{d.shape[1]} but the colour image {hw[0]}x{hw[1]} "
            "(HxW): resized to it (nearest)"
        )
        d = cv2.resize(d, (hw[1], hw[0]), interpolation=cv2.INTER_NEAREST)
    return d

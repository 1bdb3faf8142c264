"""What ``geomprompt predict`` reads: images, depth maps, video frames, and which inputs to run.

Depth files: 8-bit (and grey stored as RGB) are read by the dataset's own reader
(:func:`geomprompt.data.dataset.load_depth`), so predict feeds the segmenter the 8-bit depth
evaluation feeds it for the same file; depth in sensor units (16-bit PNGs: millimetres; float
TIFFs: metres; ``depth_scale`` for other units; a dataset's own format by name,
:mod:`geomprompt.depth_formats`) is decoded to metres and encoded for the segmenter
(:mod:`geomprompt.depth_encoding`), not divided by 256. Datasets stored in 16-bit keep the
dataset's rule (docs/recordings.md, "Depth units and encoding").
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "IMAGE_EXTS",
    "VIDEO_EXTS",
    "DepthFrames",
    "Reading",
    "depth_for",
    "images_in",
    "input_jobs",
    "iter_video",
    "check_depth_video",
    "depth_metres",
    "metres_and_note",
    "read_depth",
    "read_depth_array",
    "read_depth_input",
    "read_depth_m",
    "read_image",
    "unique_stem",
]

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v"}


def read_image(path: str | Path) -> np.ndarray:
    """An image file -> ``(H,W,3)`` uint8 RGB, with a clear error when it cannot be read."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {path}: not an image file OpenCV can decode")
    return np.ascontiguousarray(img[..., ::-1])


def _metric_units(d: np.ndarray) -> bool:
    """A one-channel map in sensor units (wide integers or floats), not 8-bit depth."""
    wide = np.issubdtype(d.dtype, np.integer) and d.dtype.itemsize > 1
    return d.ndim == 2 and (wide or np.issubdtype(d.dtype, np.floating))


#: How a depth file is read: ``(encoding, depth scale, depth format)`` (``predict``'s
#: ``--depth-encoding``, ``--depth-scale``, ``--depth-format``).
Reading = tuple[str, float | None, str | None]


def _in_units(stored: np.ndarray, depth_format: str | None) -> bool:
    """The file is decoded to metres (a format with units, or no format and sensor units)."""
    return depth_format != "minmax8" and (depth_format is not None or _metric_units(stored))


def depth_metres(
    stored: np.ndarray,
    path: str | Path,
    depth_format: str | None = None,
    depth_scale: float | None = None,
) -> np.ndarray:
    """A depth file's stored array -> ``(H,W)`` float32 metres, NaN holes.

    ``depth_format`` names the file's format (:data:`geomprompt.depth_formats.FORMATS`);
    ``None``: 16-bit millimetres, floats metres (or ``depth_scale`` metres per unit). Depth
    unlike an indoor sensor's (most pixels beyond 10 m or below 0.1 m) is warned once per file
    (:func:`metres_and_note`), naming the formats that fit it. A ``ValueError`` naming
    ``path`` when the array is not of the format.
    """
    from geomprompt.checks import warn_once

    metres, note = metres_and_note(stored, path, depth_format, depth_scale)
    if note:
        warn_once(f"depth-range:{path}", note)
    return metres


def metres_and_note(
    stored: np.ndarray,
    path: str | Path,
    depth_format: str | None = None,
    depth_scale: float | None = None,
) -> tuple[np.ndarray, str | None]:
    """:func:`depth_metres` without the warning: the metres and the warning's text (``None``
    when the depth is plausible)."""
    from geomprompt.depth_encoding import metric_depth
    from geomprompt.depth_formats import decode_format, range_note

    if depth_format is not None and depth_scale is not None:
        raise ValueError(
            f"depth {path}: --depth-format {depth_format} fixes the unit, so --depth-scale "
            "cannot apply: give one of them"
        )
    try:
        if depth_format is None:
            metres = metric_depth(stored, depth_scale)
            floating = np.issubdtype(np.asarray(stored).dtype, np.floating)
            read_as = f"{depth_scale} m per unit" if depth_scale else "m" if floating else "mm"
        else:
            metres, read_as = decode_format(stored, depth_format), depth_format
    except ValueError as err:
        raise ValueError(f"depth {path} {err}" if str(err).startswith(("is ", "has ", "holds "))
                         else f"depth {path}: {err}") from None  # fmt: skip
    return metres, range_note(stored, metres, read_as, f"depth {path}")


def read_depth_m(
    path: str | Path, depth_format: str | None = None, depth_scale: float | None = None
) -> np.ndarray:
    """A depth file -> ``(H,W)`` float32 metres, NaN holes (:func:`depth_metres`): e.g.
    ``gp.read_depth_m("0001.png", "tum")``. 8-bit depth holds no metres (a ``ValueError``)."""
    stored = read_depth_array(path)
    if depth_format is None and not _metric_units(stored):
        raise ValueError(
            f"depth {path} is {stored.dtype} {'x'.join(map(str, stored.shape))}: 8-bit depth is "
            "already encoded and holds no metres (read it with read_depth)"
        )
    return depth_metres(stored, path, depth_format, depth_scale)


def read_depth(
    path: str | Path,
    encoding: str = "minmax8",
    depth_scale: float | None = None,
    depth_format: str | None = None,
) -> np.ndarray:
    """A depth image -> the ``(H,W)`` uint8 depth the segmenter is fed.

    ``depth_format`` (:data:`geomprompt.depth_formats.FORMATS`: ``mm``, ``m``, ``tum``,
    ``sunrgbd-raw``, ``nyu-raw``, ``redwood``, ``minmax8``) names how the file stores depth;
    ``None``: 8-bit grey as is and grey stored as RGB/RGBA (equal channels) as channel 0,
    exactly as the dataset reads it for evaluation; a 16-bit image is millimetres and a float
    image metres (or ``depth_scale`` metres per unit). Depth in units is decoded to metres
    (:func:`depth_metres`) and encoded by ``encoding``
    (:func:`geomprompt.depth_encoding.encode_depth`: ``minmax8`` = per-image min-max,
    near = 0, holes 0). A colour image, an unreadable file or a file not of the format is a
    ``ValueError`` naming it.
    """
    from geomprompt.data.dataset import load_depth

    stored = read_depth_array(path)
    if _in_units(stored, depth_format):
        return _encoded(stored, path, encoding, depth_scale, depth_format)
    if depth_format == "minmax8" and _metric_units(stored):
        raise ValueError(
            f"depth {path} is {stored.dtype} depth, but minmax8 is 8-bit: name its unit with "
            "--depth-format (mm, m, tum, sunrgbd-raw, nyu-raw, redwood)"
        )
    return load_depth(Path(path))


def _encoded(stored: np.ndarray, path: str | Path, encoding: str, scale: float | None,
             depth_format: str | None = None) -> np.ndarray:  # fmt: skip
    from geomprompt.depth_encoding import encode_depth

    metres = depth_metres(stored, path, depth_format, scale)
    try:
        return encode_depth(metres, encoding)
    except ValueError as err:
        raise ValueError(f"depth {path}: {err}") from None


def read_depth_input(
    path: str | Path,
    raw: bool,
    encoding: str = "minmax8",
    depth_scale: float | None = None,
    depth_format: str | None = None,
) -> np.ndarray:
    """What predict passes the pipeline for a depth file: :func:`read_depth`, or with ``raw``
    (``--route``, which judges the depth instead of refusing it) the stored array, where depth
    in sensor units is still encoded (the router judges the encoded map)."""
    if not raw:
        return read_depth(path, encoding, depth_scale, depth_format)
    stored = read_depth_array(path)
    if _in_units(stored, depth_format):
        return _encoded(stored, path, encoding, depth_scale, depth_format)
    return stored


def read_depth_array(path: str | Path) -> np.ndarray:
    """A depth image as stored (uint8, uint16, ...), not yet decoded: what ``--route auto``
    judges (:func:`geomprompt.routing.health.prepare_depth` decodes it as the dataset does)."""
    from PIL import Image

    try:
        with Image.open(path) as img:
            return np.array(img)
    except Exception as err:  # PIL raises several types for unreadable files
        raise ValueError(f"cannot read depth {path}: {err}") from None


class DepthFrames:
    """The depth of each frame of a video: ``frames(index) -> array or None``.

    ``path`` is a folder of depth images, frame ``i`` being the ``i``-th in name order (``None``
    past the last one), or a depth video (channel 0 of its frames; lossless codecs only keep
    the values). Images are read by :func:`read_depth_input` (``raw``: for ``--route``;
    ``reading``: the encoding, depth scale and depth format of the files).
    """

    def __init__(self, path: str | Path, raw: bool = False,
                 reading: Reading = ("minmax8", None, None)) -> None:  # fmt: skip
        self.path, self.raw, self.reading = Path(path), raw, reading
        self.files = images_in(self.path) if self.path.is_dir() else None
        self._video: Iterator[tuple[int, np.ndarray]] | None = None
        self._last: tuple[int, np.ndarray] | None = None

    def __call__(self, index: int) -> np.ndarray | None:
        if self.files is not None:
            if index >= len(self.files):
                return None
            file = self.files[index]
            return read_depth_input(file, self.raw, *self.reading)
        if self._video is None:
            self._video = iter_video(self.path)
        while self._last is None or self._last[0] < index:
            nxt = next(self._video, None)
            if nxt is None:
                return None
            self._last = nxt
        return np.ascontiguousarray(self._last[1][..., 0]) if self._last[0] == index else None


def iter_video(
    path: str | Path, every: int = 1, max_frames: int | None = None
) -> Iterator[tuple[int, np.ndarray]]:
    """``(index, rgb)`` frames of a video file; a clear error when it cannot be decoded."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    ok, frame = cap.read() if cap.isOpened() else (False, None)
    if not ok:
        cap.release()
        raise ValueError(f"cannot read video {path}: OpenCV could not decode a frame")
    index = done = 0
    try:
        while ok:
            if index % every == 0:
                yield index, np.ascontiguousarray(frame[..., ::-1])
                done += 1
                if max_frames is not None and done >= max_frames:
                    return
            ok, frame = cap.read()
            index += 1
    finally:
        cap.release()


def images_in(folder: Path) -> list[Path]:
    """The images of ``folder`` in name order; an error naming the folder when it has none."""
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS)
    if not files:
        raise ValueError(f"folder {folder} holds no images ({', '.join(sorted(IMAGE_EXTS))})")
    return files


def depth_for(folder: Path, stem: str) -> Path:
    """The depth image of ``folder`` named like the image ``stem`` (any image extension)."""
    matches = [p for p in folder.iterdir() if p.stem == stem and p.suffix.lower() in IMAGE_EXTS]
    if not matches:
        raise FileNotFoundError(f"no depth named {stem}.* in {folder} for the image {stem}")
    return matches[0]


def input_jobs(
    inputs: list[str], depths: list[str] | None
) -> Iterator[tuple[str, Path, Path | None]]:
    """``(kind, path, depth)`` per input, ``kind`` one of ``image``, ``folder``, ``video``,
    ``recording`` (:func:`geomprompt.recordings.is_recording`), or ``realsense`` / ``camera``
    for the live cameras (``realsense``, ``camera:N``: :mod:`geomprompt.predict.live`); every
    path is checked to exist and a depth video to be grey."""
    if depths is not None and len(depths) != len(inputs):
        raise ValueError(f"--depth got {len(depths)} paths for {len(inputs)} inputs: give one each")
    from geomprompt.predict.live import live_name

    for i, name in enumerate(inputs):
        path = Path(name)
        live = live_name(name) if not path.exists() else None
        if live is not None:
            if depths and depths[i]:
                raise ValueError(f"{name} is a live camera: drop --depth for it")
            yield live, path, None
            continue
        if not path.exists():
            raise FileNotFoundError(f"input {path} does not exist")
        depth = Path(depths[i]) if depths else None
        if depth is not None and not depth.exists():
            raise FileNotFoundError(f"depth {depth} does not exist")
        from geomprompt.recordings.bag import is_recording

        if is_recording(path):
            kind = "recording"
            if depth is not None:
                raise ValueError(
                    f"{path} is a recording, which holds its own depth: drop --depth for it (name "
                    "the depth topic with --depth-topic)"
                )
        elif path.is_dir():
            kind = "folder"
            _check_not_a_bag_without_metadata(path)
        elif path.suffix.lower() in VIDEO_EXTS:
            kind = "video"
            if depth is not None and not depth.is_dir() and depth.suffix.lower() not in VIDEO_EXTS:
                raise ValueError(
                    f"{path} is a video, so its --depth {depth} must be a folder of depth images "
                    "(one per frame, in name order) or a depth video"
                )
            if depth is not None and not depth.is_dir():
                check_depth_video(depth)
        else:
            kind = "image"
        if kind == "folder" and depth is not None and not depth.is_dir():
            raise ValueError(f"{path} is a folder, so its --depth {depth} must be a folder too")
        yield kind, path, depth


def _check_not_a_bag_without_metadata(folder: Path) -> None:
    """A ``ValueError`` when ``folder`` holds ROS 2 storage files (``.db3``, ``.mcap``) but no
    ``metadata.yaml``: a bag folder that lost it, not a folder of images."""
    stored = sorted(p.name for p in folder.iterdir() if p.suffix.lower() in (".db3", ".mcap"))
    if stored:
        first = folder / stored[0]
        raise ValueError(
            f"{folder} holds {', '.join(stored)} but no metadata.yaml, so it is not a readable "
            f"ROS 2 bag folder: rebuild the metadata with `ros2 bag reindex {folder}`, or give "
            f"the file itself{f' ({first})' if first.suffix.lower() == '.mcap' else ''} as INPUT"
        )


def check_depth_video(path: Path) -> None:
    """A ``ValueError`` when the first frame of the depth video ``path`` is in colour (its
    channels differ beyond what a lossy codec does to a grey frame) or cannot be read."""
    _, first = next(iter_video(path, 1, 1))
    c = first.astype(np.int16)
    spread = np.abs(c - c.mean(axis=2, keepdims=True)).mean()
    if spread > 2.0:
        raise ValueError(
            f"--depth {path} is a colour video (its channels differ, mean spread {spread:.1f} "
            "of 255): give a grey depth video or a folder of depth images"
        )


def unique_stem(stem: str, used: set[str]) -> str:
    """``stem``, or ``stem_1``, ``stem_2``, ... when already in ``used`` (which gets it)."""
    name, k = stem, 1
    while name in used:
        name, k = f"{stem}_{k}", k + 1
    used.add(name)
    return name

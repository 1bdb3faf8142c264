"""What ``geomprompt predict`` reads: images, depth maps, video frames, and which inputs to run.

Depth files are read by the dataset's own reader (:func:`geomprompt.data.dataset.load_depth`,
decoded by :func:`~geomprompt.data.dataset.decode_depth`), so predict feeds the segmenter the
8-bit depth evaluation feeds it for the same file.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np

__all__ = [
    "IMAGE_EXTS",
    "VIDEO_EXTS",
    "DepthFrames",
    "depth_for",
    "images_in",
    "input_jobs",
    "iter_video",
    "read_depth",
    "read_depth_array",
    "read_image",
    "unique_stem",
]

IMAGE_EXTS = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp"}
VIDEO_EXTS = {".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v"}


def read_image(path: str | Path) -> np.ndarray:
    """An image file -> ``(H,W,3)`` uint8 RGB, with a clear error when it cannot be read."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"cannot read image {path}: not an image file OpenCV can decode")
    return np.ascontiguousarray(img[..., ::-1])


def read_depth(path: str | Path) -> np.ndarray:
    """A depth image -> ``(H,W)`` uint8, exactly as the dataset reads it for evaluation.

    8-bit grey as is; grey stored as RGB/RGBA (equal channels) gives channel 0; 16-bit depth
    becomes ``clip(d/256, 0, 255)`` truncated. A colour image or an unreadable file is a
    ``ValueError`` naming the file.
    """
    from geomprompt.data.dataset import load_depth

    return load_depth(Path(path))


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
    the values). ``raw`` gives the stored arrays (:func:`read_depth_array`), else the decoded
    8-bit depth (:func:`read_depth`).
    """

    def __init__(self, path: str | Path, raw: bool = False) -> None:
        self.path, self.raw = Path(path), raw
        self.files = images_in(self.path) if self.path.is_dir() else None
        self._video: Iterator[tuple[int, np.ndarray]] | None = None
        self._last: tuple[int, np.ndarray] | None = None

    def __call__(self, index: int) -> np.ndarray | None:
        if self.files is not None:
            if index >= len(self.files):
                return None
            file = self.files[index]
            return read_depth_array(file) if self.raw else read_depth(file)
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
    """``(kind, path, depth)`` per input, ``kind`` one of ``image``, ``folder``, ``video``;
    every path is checked to exist."""
    if depths is not None and len(depths) != len(inputs):
        raise ValueError(f"--depth got {len(depths)} paths for {len(inputs)} inputs: give one each")
    for i, name in enumerate(inputs):
        path = Path(name)
        if not path.exists():
            raise FileNotFoundError(f"input {path} does not exist")
        depth = Path(depths[i]) if depths else None
        if depth is not None and not depth.exists():
            raise FileNotFoundError(f"depth {depth} does not exist")
        if path.is_dir():
            kind = "folder"
        elif path.suffix.lower() in VIDEO_EXTS:
            kind = "video"
            if depth is not None and not depth.is_dir() and depth.suffix.lower() not in VIDEO_EXTS:
                raise ValueError(
                    f"{path} is a video, so its --depth {depth} must be a folder of depth images "
                    "(one per frame, in name order) or a depth video"
                )
        else:
            kind = "image"
        if kind == "folder" and depth is not None and not depth.is_dir():
            raise ValueError(f"{path} is a folder, so its --depth {depth} must be a folder too")
        yield kind, path, depth


def unique_stem(stem: str, used: set[str]) -> str:
    """``stem``, or ``stem_1``, ``stem_2``, ... when already in ``used`` (which gets it)."""
    name, k = stem, 1
    while name in used:
        name, k = f"{stem}_{k}", k + 1
    used.add(name)
    return name

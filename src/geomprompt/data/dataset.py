"""RGB-D segmentation datasets in the SUN RGB-D / NYUv2 layout (and any folder laid out alike).

Layout (docs/data.md), as used by DFormer (VCIP-RGBD/DFormer, MIT licence) and
GeminiFusion (JiaDingCN/GeminiFusion, MIT licence), for the paper "GeomPrompt"::

    root/RGB/<name>.jpg       colour image
    root/Depth/<name>.png     depth: 8-bit grey (near = 0), grey stored as RGB/RGBA, or 16-bit
    root/labels/<name>.png    labels, 0 = unlabelled, k = class k-1   (NYUv2: root/Label/)
    root/train.txt, test.txt  one image per line
    root/classes.txt          optional: class names, one per line, in label order

Split-file lines are either DFormer's ``RGB/<name>.jpg`` (the depth and label paths follow from
the name) or GeminiFusion's tab-separated ``rgb<TAB>label<TAB>depth`` (paths relative to the
root; whitespace-separated triples are accepted too).

Class names: the ``classes`` argument if given, else ``root/classes.txt``, else the NYUv2 40
names when the folder has ``Label/`` and no ``labels/`` (NYU layout), else the SUN RGB-D 37.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image
from torch.utils.data import Dataset, get_worker_info

from geomprompt.constants import IGNORE_INDEX
from geomprompt.data.classes import NYUV2_CLASSES, SUNRGBD_CLASSES


class DatasetError(ValueError):
    """A dataset folder, split file or image is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class Entry:
    """The three files of one sample."""

    name: str
    rgb: Path
    depth: Path
    label: Path


def resolve_classes(
    root: Path, classes: Sequence[str] | str | os.PathLike | None = None
) -> tuple[tuple[str, ...], str]:
    """Class names and where they came from (see the module docstring for the rule).

    Args:
        root: dataset folder.
        classes: explicit names, or a path to a names file (one per line).

    Returns:
        (names, source) where source is a short description used in error messages.
    """
    if classes is not None and not isinstance(classes, (str, os.PathLike)):
        names = tuple(str(c) for c in classes)
        source = "the classes argument"
    else:
        path = Path(classes) if classes is not None else root / "classes.txt"
        if classes is None and not path.is_file():
            if (root / "Label").is_dir() and not (root / "labels").is_dir():
                return NYUV2_CLASSES, "the NYUv2 default (the folder has Label/)"
            return SUNRGBD_CLASSES, "the SUN RGB-D default (no classes.txt)"
        if not path.is_file():
            raise DatasetError(f"class-names file {path} does not exist")
        names = tuple(line.strip() for line in path.read_text().splitlines() if line.strip())
        source = str(path)
    if not names:
        raise DatasetError(f"{source} lists no class names (expected one name per line)")
    if len(names) > 254:
        raise DatasetError(f"{source} lists {len(names)} classes; uint8 labels allow at most 254")
    return names, source


def _label_dir(root: Path) -> Path:
    for sub in ("labels", "Label"):
        if (root / sub).is_dir():
            return root / sub
    raise DatasetError(
        f"{root} has no labels/ (SUN RGB-D layout) or Label/ (NYUv2 layout) folder; expected "
        "root/labels/<name>.png next to root/RGB/<name>.jpg and root/Depth/<name>.png"
    )


def _split_file(root: Path, split: str | os.PathLike) -> Path:
    if isinstance(split, str) and "/" not in split and not split.endswith(".txt"):
        path = root / f"{split}.txt"
        if path.is_file():
            return path
        raise DatasetError(
            f"split file {path} does not exist; expected root/{split}.txt with one line per "
            "image (RGB/<name>.jpg), or give the split as a path to a list file (--split, "
            "--val-split of training)"
        )
    path = Path(split)
    if not path.is_absolute() and not path.is_file():
        path = root / path
    if not path.is_file():
        raise DatasetError(
            f"split list {split} does not exist (looked at {path}); expected a list file with "
            "one line per image (RGB/<name>.jpg), given to --split (--val-split of training)"
        )
    return path


def read_split(root: Path, split: str | os.PathLike) -> list[Entry]:
    """Parse a split file into entries; every listed file must exist.

    Raises:
        DatasetError: missing folder or split file, malformed line, missing files, empty split.
    """
    if root.exists() and not root.is_dir():
        raise DatasetError(
            f"dataset folder {root} is a file; expected a folder in the SUN RGB-D / NYUv2 layout "
            "(RGB/, Depth/, labels/, train.txt, test.txt): pass the folder to --data"
        )
    if not root.is_dir():
        raise DatasetError(f"dataset folder {root} does not exist")
    path = _split_file(root, split)
    entries: list[Entry] = []
    label_dir: Path | None = None
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split("\t") if "\t" in line else line.split()
        parts = [p.strip() for p in parts if p.strip()]
        if len(parts) == 3:  # GeminiFusion order: rgb, label, depth
            rgb, label, depth = (_resolve(root, p) for p in parts)
            name = Path(parts[0]).stem
        elif len(parts) == 1:  # DFormer: RGB/<name>.jpg
            name = Path(parts[0]).stem
            label_dir = label_dir or _label_dir(root)
            rgb = _resolve(root, parts[0] if "/" in parts[0] else f"RGB/{name}.jpg")
            depth = root / "Depth" / f"{name}.png"
            label = label_dir / f"{name}.png"
        else:
            raise DatasetError(
                f"{path}:{number}: expected 'RGB/<name>.jpg' or 'rgb<TAB>label<TAB>depth', "
                f"got {len(parts)} fields: {raw!r}"
            )
        entries.append(Entry(name, rgb, depth, label))
    if not entries:
        raise DatasetError(f"split file {path} lists no images")
    missing = [str(p) for e in entries for p in (e.rgb, e.depth, e.label) if not p.is_file()]
    if missing:
        shown = "\n  ".join(missing[:5])
        more = f"\n  ... and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise DatasetError(
            f"{len(missing)} file(s) listed in {path} do not exist:\n  {shown}{more}"
        )
    return entries


def _resolve(root: Path, rel: str) -> Path:
    p = Path(rel)
    return p if p.is_absolute() else root / p


def _open(path: Path, what: str) -> Image.Image:
    try:
        img = Image.open(path)
        img.load()
    except Exception as err:  # PIL raises many types for broken files
        raise DatasetError(f"cannot read {what} {path}: {err}") from err
    return img


def load_rgb(path: Path) -> np.ndarray:
    """An image file as ``(H, W, 3)`` uint8 in RGB order."""
    img = _open(path, "RGB image")
    return np.array(img.convert("RGB"))


#: An integer depth wider than 8 bits whose largest value is below this reads as at most 63 of
#: 0..255 under ``d/256``: most likely millimetres, not depth spanning 0..65535.
DIM_DEPTH_MAX = 64 * 256


def depth_scale_note(depth: np.ndarray, what: str = "depth map") -> str | None:
    """What is odd about the scale of a stored depth array, or ``None``.

    Integer depth wider than 8 bits is read as ``d/256`` (:func:`decode_depth`); values that
    stay below :data:`DIM_DEPTH_MAX` (e.g. millimetres, 0..3825 -> 0..14) then feed the
    segmenter a nearly black 8-bit depth. The note gives the numbers and how to rescale.
    """
    d = np.asarray(depth)
    if d.size == 0 or d.dtype == np.uint8 or not np.issubdtype(d.dtype, np.integer):
        return None
    lo, hi = int(d.min()), int(d.max())
    if hi >= DIM_DEPTH_MAX:
        return None
    return (
        f"{what} is {8 * d.dtype.itemsize}-bit with values {lo}..{hi} (millimetres?), read as "
        f"d/256 = {lo // 256}..{hi // 256} of the 0..255 depth the segmenters expect (nearly "
        "black); store 8-bit grey depth (near = 0), e.g. round(255 * d / d.max()), or 16-bit "
        "values spanning 0..65535"
    )


def decode_depth(depth: np.ndarray, what: str = "depth map") -> np.ndarray:
    """The one depth decoding of the package: a stored depth array -> ``(H, W)`` uint8.

    Every path that reads a dataset's depth goes through here (evaluation and training, and
    8-bit depth files given to ``predict``), so they all feed the segmenter the same 8-bit depth
    (near = 0, as stored). Depth in sensor units (a 16-bit millimetre file given to ``predict``,
    a robot recording) is encoded by :mod:`geomprompt.depth_encoding` instead; docs/recordings.md,
    "Depth units and encoding", says which rule applies where:

    * ``(H, W)`` uint8: as is;
    * ``(H, W, C)``: channel 0; with 3 or 4 channels (RGB/RGBA) the colour channels must be
      equal (a grey depth stored as colour), with 1 or 2 (grey, grey + alpha) channel 0;
    * wider integers (16-bit PNGs, ...): ``clip(d/256, 0, 255)`` truncated
      (:func:`geomprompt.corruptions.exact.to_uint8_depth`);
    * floats: already on the 8-bit scale, clipped to 0..255 and truncated like the 16-bit case.

    Wide integer depth whose values stay far below the 16-bit range (millimetres) gets the
    warning of :func:`depth_scale_note`, said here once per command run
    (:func:`geomprompt.checks.warn_once`; never from a data-loader worker: the dataset decodes
    its first depth file when it is built, in the main process).

    Raises:
        DatasetError: a colour image, a bad shape or dtype, or NaN values.
    """
    d = np.asarray(depth)
    if d.ndim == 3:
        if d.shape[2] in (3, 4):
            c = d[..., :3]
            if not (np.array_equal(c[..., 0], c[..., 1]) and np.array_equal(c[..., 0], c[..., 2])):
                raise DatasetError(
                    f"{what} is a colour image whose channels differ; expected a grey depth PNG "
                    "(8-bit, or 16-bit, or RGB/RGBA with R=G=B)"
                )
        elif d.shape[2] not in (1, 2):
            raise DatasetError(f"{what} has {d.shape[2]} channels; expected a grey depth map")
        d = d[..., 0]
    if d.ndim != 2:
        raise DatasetError(
            f"{what} must be (H, W) (or (H, W, C), value in channel 0), got {d.shape}"
        )
    if d.dtype == np.uint8:
        return np.ascontiguousarray(d)
    if d.dtype == np.bool_ or not (
        np.issubdtype(d.dtype, np.integer) or np.issubdtype(d.dtype, np.floating)
    ):
        raise DatasetError(f"{what} has dtype {d.dtype}; expected uint8, uint16 or float values")
    if np.issubdtype(d.dtype, np.floating):
        d = d.astype(np.float32)
        if np.isnan(d).any():
            raise DatasetError(
                f"{what} carries NaN values: depth in metres with NaN holes goes in as "
                "Pipeline(...)(rgb, depth_m=metres) (or gp.encode_depth(metres)); depth on the "
                "8-bit scale: fill the NaN with 0 (= missing) first"
            )
        return np.clip(d, 0.0, 255.0).astype(np.uint8)
    from geomprompt.corruptions.exact import to_uint8_depth

    note = depth_scale_note(d, what)
    if note and get_worker_info() is None:
        from geomprompt.checks import warn_once

        warn_once("depth-scale", note)
    return to_uint8_depth(d)


def load_depth(path: Path) -> np.ndarray:
    """A depth PNG as ``(H, W)`` uint8 (near = 0 as stored), decoded by :func:`decode_depth`.

    8-bit grey is returned as is; RGB/RGBA/LA with equal colour channels give channel 0;
    16-bit (or 32-bit integer) depth is mapped with ``clip(d/256, 0, 255)``
    (:func:`geomprompt.corruptions.exact.to_uint8_depth`).
    """
    img = _open(path, "depth map")
    if img.mode not in ("RGB", "RGBA", "LA", "L") and not img.mode.startswith("I"):
        raise DatasetError(
            f"depth map {path} has PIL mode {img.mode!r}; expected 8-bit grey (L), 16-bit (I;16) "
            "or RGB/RGBA with equal channels"
        )
    return decode_depth(np.array(img), f"depth map {path}")


def load_label(path: Path, num_classes: int, source: str = "") -> np.ndarray:
    """A label PNG as ``(H, W)`` int64 class indices: stored ``k`` -> ``k - 1``, 0 and 255 ->
    255 (ignore).

    Raises:
        DatasetError: colour labels or a value above ``num_classes``.
    """
    img = _open(path, "label map")
    if img.mode not in ("L", "P") and not img.mode.startswith("I"):
        raise DatasetError(
            f"label map {path} has PIL mode {img.mode!r}; expected single-channel uint8 "
            "labels (0 = unlabelled, k = class k-1), not a colour-coded image"
        )
    raw = np.asarray(img).astype(np.int64)
    bad = (raw > num_classes) & (raw != 255)
    if bad.any():
        value = int(raw[bad].max())
        raise DatasetError(
            f"label map {path} holds value {value}, but there are {num_classes} classes "
            f"(from {source or 'the class list'}), so stored labels must be 0..{num_classes} "
            f"(or 255); add a classes.txt to {path.parent.parent} listing every class, one "
            "name per line"
        )
    return np.where((raw == 0) | (raw == 255), IGNORE_INDEX, raw - 1)


class RGBDDataset(Dataset):
    """RGB-D semantic segmentation samples from a SUN RGB-D/NYUv2-style folder.

    Each item is a dict. Without a transform: ``rgb`` ``(H, W, 3)`` uint8 (RGB order),
    ``depth_u8`` ``(H, W)`` uint8, ``label`` ``(H, W)`` int64 (255 = ignore), ``index``,
    ``name``. With :class:`~geomprompt.data.transforms.TrainTransform` or ``EvalTransform``:
    ``rgb`` ``(3, H, W)`` float ImageNet-normalised, ``depth`` ``(1, H, W)`` float on the 0..255
    scale, ``depth_u8`` ``(H, W)`` uint8 tensor, ``label`` ``(H, W)`` int64 tensor.

    Args:
        root: dataset folder.
        split: ``"train"``, ``"test"`` (``root/<split>.txt``) or a path to a list file.
        transform: called as ``transform(sample)`` on the raw dict.
        classes: class names, or a path to a names file; default: see the module docstring.
        depth_fn: optional ``depth_fn(depth_u8, index) -> depth_u8`` applied to the raw depth
            before the transform (e.g. a corruption at the stored resolution).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        split: str | os.PathLike = "train",
        transform: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
        classes: Sequence[str] | str | os.PathLike | None = None,
        depth_fn: Callable[[np.ndarray, int], np.ndarray] | None = None,
    ) -> None:
        self.root = Path(root)
        self.entries = read_split(self.root, split)
        self.classes, self._class_source = resolve_classes(self.root, classes)
        self.transform = transform
        self.depth_fn = depth_fn
        self.split = split
        try:  # decoded now: a note on the depth's scale is said before any long work
            load_depth(self.entries[0].depth)
        except DatasetError:
            pass  # reported with the sample when it is read

    @property
    def num_classes(self) -> int:
        return len(self.classes)

    @property
    def names(self) -> list[str]:
        return [e.name for e in self.entries]

    def __len__(self) -> int:
        return len(self.entries)

    def set_epoch(self, epoch: int) -> None:
        """Forward the epoch to the transform (random augmentation depends on it)."""
        if hasattr(self.transform, "set_epoch"):
            self.transform.set_epoch(epoch)

    def load(self, index: int) -> dict[str, Any]:
        """The raw sample ``index`` (numpy arrays, no transform), with size checks."""
        e = self.entries[index]
        rgb = load_rgb(e.rgb)
        depth = load_depth(e.depth)
        label = load_label(e.label, self.num_classes, self._class_source)
        if not (rgb.shape[:2] == depth.shape == label.shape):
            raise DatasetError(
                f"sizes of sample {e.name!r} disagree: RGB {e.rgb} is {rgb.shape[0]}x"
                f"{rgb.shape[1]}, depth {e.depth} is {depth.shape[0]}x{depth.shape[1]}, "
                f"label {e.label} is {label.shape[0]}x{label.shape[1]}; all three must match"
            )
        if self.depth_fn is not None:
            depth = np.asarray(self.depth_fn(depth, index))
            if depth.dtype != np.uint8 or depth.shape != label.shape:
                raise DatasetError(
                    f"depth_fn must return uint8 {label.shape}, got {depth.dtype} {depth.shape}"
                )
        return {"rgb": rgb, "depth_u8": depth, "label": label, "index": index, "name": e.name}

    def __getitem__(self, index: int) -> dict[str, Any]:
        if index < 0:
            index += len(self)
        if not 0 <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        sample = self.load(index)
        return self.transform(sample) if self.transform is not None else sample

    def __repr__(self) -> str:
        return (
            f"RGBDDataset(root={str(self.root)!r}, split={str(self.split)!r}, "
            f"n={len(self)}, classes={self.num_classes})"
        )
